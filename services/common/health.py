"""Container health checks: a service's readiness file (kept fresh while it is on the bus) and the router's port.

Why a local file and not a Zenoh liveliness query: the check runs as a separate process inside the container
(`docker compose` health check), and a Zenoh session of its own would need an identity (a certificate the
container does not hold for it) and an ACL grant on `alive/*`, plus ~0.5 s to open each time. The service
itself knows best whether it is ready and on the bus, so it says so in a file:

- `Node.announce()` (services/common/bus.py) starts a `Readiness`: a small daemon thread that rewrites the file
  every REFRESH_S while the session reaches a router (`session.info.routers_zid()`, a local call, no traffic),
  and removes it when the node closes. Only when SWAB_HEALTH_FILE names the file (the Dockerfile sets it; one
  service per container); elsewhere (tests, `swab up`) nothing is written.
- `python -m services.common.health` checks it: the file exists, is younger than MAX_AGE_S (a frozen process or
  a session cut off from its router stops refreshing it), and names a process that still runs (the pid and its
  start time: a restarted container must not pass on the file its previous run left behind).

A service loop that hangs while its process and session live is not seen here: that is what the bus heartbeats
and the deadman are for (docs/safety.md), and a restart would not make a stuck actuator safe anyway.

The router: its TLS port is in the LISTEN state (/proc/net/tcp*). Not a TCP connect: the router's audit logs
every connection that does not finish a TLS handshake as refused, and a probe every few seconds would bury
real refusals.

Exit codes (Docker's): 0 healthy, 1 unhealthy; the one output line says why (`docker inspect` keeps it).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

ENV = "SWAB_HEALTH_FILE"
REFRESH_S = 2.0
# Three refreshes missed: a loaded machine delays a 2 s daemon thread by far less, a frozen one misses all.
MAX_AGE_S = 6.0
HEALTHY, UNHEALTHY = 0, 1
_LISTEN = "0A"  # TCP_LISTEN in /proc/net/tcp's `st` column


def _start_time(pid: int) -> str | None:
    """The process's start time (clock ticks since boot, /proc/PID/stat field 22), None when it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name (field 2) is in parentheses and may hold spaces: split after its closing one.
    fields = stat.rsplit(")", 1)[-1].split()
    return fields[19] if len(fields) > 19 else None


class Readiness:
    """Keeps `path` fresh every `refresh_s` while `connected()` holds; `undeclare()` stops and removes it.

    Named like a Zenoh entity's teardown so a Node closes it with its declarations, newest first.
    """

    def __init__(self, path: str | Path, name: str, connected: Callable[[], bool],
                 refresh_s: float = REFRESH_S) -> None:
        self.path = Path(path)
        self.name = name
        self._connected = connected
        self._refresh_s = refresh_s
        self._stop = threading.Event()
        self.written = threading.Event()  # set at every write (for a test, or a caller that waits for the first)
        pid = os.getpid()
        self._content = f"{name} {pid} {_start_time(pid) or '-'}\n"
        self._thread = threading.Thread(target=self._run, name=f"{name}-readiness", daemon=True)

    def start(self) -> Readiness:
        self._thread.start()
        return self

    def _write(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(self._content)
        os.replace(tmp, self.path)  # atomic: the check never reads half a file
        self.written.set()

    def _run(self) -> None:
        while True:
            try:
                if self._connected():
                    self._write()
            except Exception as exc:  # a full disk or a closing session must not kill the thread silently
                log.warning("%s: readiness file %s not refreshed: %s", self.name, self.path, exc)
            if self._stop.wait(self._refresh_s):
                return

    def undeclare(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(self._refresh_s + 1.0)
        self.path.unlink(missing_ok=True)


def announce(name: str, session: Any) -> Readiness | None:
    """The readiness file of a service that just announced itself, if SWAB_HEALTH_FILE asks for one."""
    path = os.environ.get(ENV, "")
    if not path:
        return None

    def connected() -> bool:
        return any(True for _ in session.info.routers_zid())

    log.info("%s: readiness in %s (refreshed every %.0f s while connected)", name, path, REFRESH_S)
    return Readiness(path, name, connected).start()


def check_file(path: str | Path, max_age_s: float = MAX_AGE_S, now: float | None = None) -> tuple[bool, str]:
    """(healthy, why) of a readiness file."""
    p = Path(path)
    try:
        age = (time.time() if now is None else now) - p.stat().st_mtime
        content = p.read_text().split()
    except OSError:
        return False, f"not ready: no readiness file {p} (not announced yet, or closed)"
    who = content[0] if content else "?"
    if age > max_age_s:
        return False, f"{who}: readiness file {p} is {age:.1f} s old (> {max_age_s:g} s): frozen or off the bus"
    if len(content) >= 3 and content[1].isdigit():
        started = _start_time(int(content[1]))
        if started is None or (content[2] != "-" and started != content[2]):
            return False, f"{who}: process {content[1]} that wrote {p} is gone"
    return True, f"{who}: ready and on the bus ({age:.1f} s ago)"


def listening_ports(proc_net: Path = Path("/proc/net")) -> set[int]:
    """Local TCP ports in the LISTEN state in this network namespace (IPv4 and IPv6)."""
    ports: set[int] = set()
    for name in ("tcp", "tcp6"):
        try:
            lines = (proc_net / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > 3 and cols[3] == _LISTEN:
                ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def check_listening(port: int, proc_net: Path = Path("/proc/net")) -> tuple[bool, str]:
    if port in listening_ports(proc_net):
        return True, f"port {port} is listening"
    return False, f"port {port} is not listening (router not up)"


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.common.health", description=__doc__.splitlines()[0],
                                 epilog="Exit code 0: healthy, 1: unhealthy (Docker's health-check convention).")
    ap.add_argument("--file", default=os.environ.get(ENV, ""),
                    help=f"the readiness file (default ${ENV})")
    ap.add_argument("--max-age", type=float, default=MAX_AGE_S, metavar="S",
                    help=f"oldest a fresh readiness file may be (default {MAX_AGE_S:g} s)")
    ap.add_argument("--listening", type=int, metavar="PORT",
                    help="check instead that this TCP port is listening (the router)")
    args = ap.parse_args(argv)
    if args.listening is not None:
        ok, why = check_listening(args.listening)
    elif not args.file:
        ok, why = False, f"no readiness file: set {ENV} or pass --file"
    else:
        ok, why = check_file(args.file, args.max_age)
    sys.stdout.write(why + "\n")
    return HEALTHY if ok else UNHEALTHY


if __name__ == "__main__":
    sys.exit(cli())
