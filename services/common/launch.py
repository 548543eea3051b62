"""Run services (and a router) as child processes (never forked after a Zenoh session exists); stop them cleanly."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from . import acl, tls
from .bus import zenoh_config

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]

# The SIGTERM grace: how long a process may take to leave its loops, join its threads and close its session
# before it is killed. It must exceed every service's own internal shutdown bounds (the tool head joins two
# threads for up to 5 s each, then closes its session), with room for a loaded machine (docs/timing.md).
STOP_GRACE_S = 20.0
# A shutdown slower than this is logged with the service's name, so a slow one is found before it overruns.
SLOW_STOP_S = 2.0


def describe_exit(code: int | None) -> str:
    """`killed by SIGKILL`, `exited with code 1`, `running`: the cause of an exit, for logs and status lines."""
    if code is None:
        return "running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class ServiceProcess:
    """`python -m services.<name> --config ... --connect ...` with its output in a log file.

    subprocess uses fork+exec (or posix_spawn), so the child starts a fresh interpreter and never
    inherits the parent's Zenoh session. `append=True` keeps the previous run's log (a restart), after a
    marker line `header`.
    """

    def __init__(
        self, name: str, config: str | Path, endpoint: str, extra: list[str] | None = None,
        log_dir: str | Path | None = None, append: bool = False, header: str | None = None,
    ) -> None:
        self.name = name
        cmd = [sys.executable, "-m", f"services.{name}", "--config", str(config), "--connect", endpoint]
        d = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="swab-"))
        d.mkdir(parents=True, exist_ok=True)
        self.log_path = d / f"{name}.log"
        self._log = open(self.log_path, "a+b" if append else "w+b")  # noqa: SIM115 - lives as long as the process
        if header:
            self._log.write(f"--- {header} ---\n".encode())
            self._log.flush()
        env = {**os.environ, "SWAB_PARENT_PID": str(os.getpid())}
        self.started_at = time.monotonic()
        self._term_at: float | None = None
        self.proc = subprocess.Popen(cmd + (extra or []), cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=env)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def tail(self, n: int = 15) -> str:
        """The last `n` lines of the log: what the process said before it died."""
        return "\n".join(self.output().splitlines()[-n:])

    def terminate(self) -> None:
        """Send SIGTERM (no wait); `wait_stopped` then bounds the exit."""
        if self.proc.poll() is None:
            self._term_at = time.monotonic()
            self.proc.send_signal(signal.SIGTERM)

    def wait_stopped(self, timeout: float = STOP_GRACE_S) -> int:
        """Wait up to `timeout` after the SIGTERM, then SIGKILL; logs a slow or overrun shutdown by name."""
        t0 = self._term_at
        if t0 is not None:
            try:
                self.proc.wait(max(0.0, t0 + timeout - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("%s (pid %d) overran its %.0f s SIGTERM grace: killing it; its log ends:\n%s",
                          self.name, self.proc.pid, timeout, self.tail(5))
                self.proc.kill()
            self.proc.wait()
            took = time.monotonic() - t0
            if took > SLOW_STOP_S:
                log.warning("%s (pid %d) took %.1f s to stop after SIGTERM (%s)", self.name, self.proc.pid, took,
                            describe_exit(self.proc.returncode))
        else:
            self.proc.wait()
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode

    def stop(self, timeout: float = STOP_GRACE_S) -> int:
        """SIGTERM, then SIGKILL after `timeout`; returns the exit code (negative for a signal)."""
        self.terminate()
        return self.wait_stopped(timeout)

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()
        if not self._log.closed:
            self._log.close()


def open_router(endpoint: str | list[str], config: str | Path = ROOT / "configs/zenoh/router.json5", *,
                pki: str | Path = ".swab/pki", insecure: bool = False, prefix: str = "swab",
                profile: str = "sim") -> zenoh.Session:
    """The embedded router: a Python session in router mode routes between clients, no zenohd needed.

    Secure (the default): it listens on TLS with the `router` certificate, requires every client's certificate
    (mutual TLS) and enforces the access control generated from the topic registry for `prefix` and
    `profile` (services/common/acl.py), deny by default. `insecure`: plain TCP, no access control.
    """
    listen = [endpoint] if isinstance(endpoint, str) else list(endpoint)
    cfg = zenoh_config(config, listen=listen, role="router", pki=pki, insecure=insecure)
    if not tls.insecure_requested(insecure):
        cfg.insert_json5("access_control", json.dumps(acl.access_control(prefix, profile)))
    return zenoh.open(cfg)


def security_args(pki: str | Path, insecure: bool) -> list[str]:
    """The command-line flags that hand a process the same security settings (`--pki DIR` / `--insecure`)."""
    return ["--insecure"] if tls.insecure_requested(insecure) else ["--pki", str(pki)]


class RouterProcess:
    """`python -m services.stack.router --listen ENDPOINT` as a child process, for a stack whose router it does
    not own (and a benchmark that kills it). `wait_ready()` waits for its "listening" line, not a sleep.
    """

    READY = "router listening on"

    def __init__(self, endpoint: str, log_dir: str | Path | None = None,
                 config: str | Path = ROOT / "configs/zenoh/router.json5", extra: list[str] | None = None) -> None:
        self.name = "router"
        self.endpoint = endpoint
        d = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="swab-"))
        d.mkdir(parents=True, exist_ok=True)
        self.log_path = d / "router.log"
        self._ready = threading.Event()
        env = {**os.environ, "SWAB_PARENT_PID": str(os.getpid())}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.stack.router", "--listen", endpoint, "--config", str(config),
             *(extra or [])],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
        # The log is copied from the pipe by a thread that also spots the readiness line.
        self._copier = threading.Thread(target=self._copy, name="router-log", daemon=True)
        self._copier.start()

    def _copy(self) -> None:
        assert self.proc.stderr is not None
        with open(self.log_path, "wb") as out:
            for line in self.proc.stderr:
                out.write(line)
                out.flush()
                if self.READY.encode() in line:
                    self._ready.set()
        # EOF comes just before the exit: reap it first, so wait_ready sees the exit code, then stop waiting.
        self.proc.wait()
        self._ready.set()

    def wait_ready(self, timeout: float = 20.0) -> None:
        """Block until the router listens; RuntimeError naming the exit if it died or did not come up."""
        ok = self._ready.wait(timeout)
        if not ok or self.proc.poll() is not None:
            self._copier.join(1.0)
            why = describe_exit(self.proc.poll()) if ok else f"not listening within {timeout:.0f} s"
            raise RuntimeError(f"router on {self.endpoint}: {why}; its log ends:\n{self.output()[-2000:]}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.is_file() else ""

    def stop(self, timeout: float = STOP_GRACE_S) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.error("router (pid %d) overran its %.0f s SIGTERM grace: killing it", self.proc.pid, timeout)
                self.proc.kill()
        self.proc.wait()
        self._copier.join(5.0)
        return self.proc.returncode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()
        self._copier.join(5.0)
