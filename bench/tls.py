"""The cost of security: command -> reply and publish -> receive latency, plain TCP vs mutual TLS, in one run.

Four routers, each its own process, all started up front and measured in the same run, in rounds whose order
rotates so the machine's load falls on every configuration alike:
  tcp            plain TCP, no ACL                 (`python -m services.stack.router --insecure`)
  tls            mutual TLS, no ACL, no audit      (the same router with the ACL and the audit taken out: bench-only)
  tls+acl        mutual TLS, the generated ACL     (the same router without its audit: bench-only)
  tls+acl+audit  mutual TLS, deny-by-default ACL and the router audit: the production router, unchanged
                 (`python -m services.stack.router --pki DIR`; the audit turns on Zenoh's ACL trace log)
Per configuration, two sessions in two processes, with the roles the ACL expects: this process is `task`, a
child process (bench/tls_roles.py --peer) is `motors`. `task` queries `<prefix>/motors/cmd`, which the child
answers at once in the Zenoh callback (a few bytes: the transport's round trip, not a service's thread hop); the child
publishes `<prefix>/motors/state` (1 KB, the registry's delivery) at 100 Hz and flat out, and `task` takes the
one-way latency from a CLOCK_MONOTONIC stamp in the payload (one host, one clock) in its subscriber callback.
Also: session open time (config + identity checks, then zenoh.open: the TCP or TLS handshake), and the router
process's CPU time per 1000 messages through it, over each phase summed over rounds, net of its idle CPU:
from /proc/<pid>/task/*/schedstat (ns), with utime+stime of /proc/<pid>/stat (10 ms ticks) beside it in the JSON.
Prints a table and writes bench/results/tls.json. ~50 s; `--quick` ~15 s.

  .venv/bin/python bench/tls.py [--quick] [--rounds 3] [--queries 600] [--seconds 2] [--flat-seconds 1] [--opens 5]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import os
import platform
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tls_roles import CMD, HEADER, KEYS, PAYLOAD_B, PREFIX, ROUTER_CONFIG, STATE  # noqa: E402

from services.common import pki as pkilib  # noqa: E402
from services.common import tls  # noqa: E402
from services.common.bus import BusConfig, open_session, wait_alive, zenoh_config  # noqa: E402
from services.common.launch import RouterProcess, describe_exit  # noqa: E402

ROLES_PY = str(Path(__file__).resolve().with_name("tls_roles.py"))
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")

# name, description, router variant (None: services.stack.router unchanged), plain TCP
CONFIGS: list[tuple[str, str, str | None, bool]] = [
    ("tcp", "plain TCP, no ACL", None, True),
    ("tls", "mutual TLS, no ACL", "no-acl", False),
    ("tls+acl", "mutual TLS, ACL, no audit", "no-audit", False),
    ("tls+acl+audit", "mutual TLS, ACL + audit (production)", None, False),
]


class VariantRouter(RouterProcess):
    """RouterProcess (log copy, readiness line, stop) around `bench/tls_roles.py --router VARIANT`."""

    def __init__(self, endpoint: str, log_dir: str | Path, variant: str, extra: list[str]) -> None:
        self.name = "router"
        self.endpoint = endpoint
        self.log_path = Path(log_dir) / "router.log"
        self._ready = threading.Event()
        self.proc = subprocess.Popen(
            [sys.executable, ROLES_PY, "--router", variant, "--listen", endpoint,
             "--config", str(ROUTER_CONFIG), *extra],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            env={**os.environ, "SWAB_PARENT_PID": str(os.getpid())})
        self._copier = threading.Thread(target=self._copy, name="router-log", daemon=True)
        self._copier.start()


class Peer:
    def __init__(self, ep: str, pki: str, insecure: bool) -> None:
        args = [sys.executable, ROLES_PY, "--peer", ep, "--pki", pki]
        self.proc = subprocess.Popen(args + (["--insecure"] if insecure else []), cwd=ROOT,
                                     stdout=subprocess.PIPE, bufsize=0)

    def ready(self, timeout_s: float = 30.0) -> dict[str, Any]:
        assert self.proc.stdout is not None
        buf = b""
        deadline = time.monotonic() + timeout_s
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.proc.stdout], [], [], left)[0]:
                raise RuntimeError(f"motors peer: not ready within {timeout_s:.0f} s")
            chunk = os.read(self.proc.stdout.fileno(), 4096)
            if not chunk:
                raise RuntimeError(f"motors peer: {describe_exit(self.proc.wait())} before it was ready")
            buf += chunk
        line = buf.split(b"\n", 1)[0].decode()
        if not line.startswith("READY "):
            raise RuntimeError(f"motors peer said {line!r}")
        return dict(json.loads(line[6:]))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc.wait()


# --- the `task` side (this process) ---------------------------------------------------------------------
def cpu_s(pid: int) -> tuple[float, float]:
    """The router's CPU time so far, in seconds: (utime + stime of /proc/<pid>/stat, in clock ticks; the sum of
    its threads' /proc/<pid>/task/*/schedstat run time, in ns). Ticks are 10 ms, too coarse for the 100 Hz
    phases; the two agree over the flat-out phases (both in the JSON; the table uses the second)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = (int(fields[11]) + int(fields[12])) * TICK_S
    ns = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                ns += int(f.read().split()[0])
        except (FileNotFoundError, ProcessLookupError):
            continue  # a thread that just ended
    return ticks, ns * 1e-9


def stats_ms(values_ns: list[int] | list[float], scale: float = 1e-6) -> dict[str, float]:
    a = np.asarray(values_ns, dtype=float) * scale
    if a.size == 0:
        return {"n": 0}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max())}


class Setup:
    """One configuration: its router, its `motors` peer, and this process's `task` session on it."""

    def __init__(self, name: str, desc: str, variant: str | None, insecure: bool, pki: str, tmp: Path) -> None:
        self.name, self.desc, self.insecure, self.pki = name, desc, insecure, pki
        self.acl = not insecure and variant != "no-acl"
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.ep = f"{'tcp' if insecure else 'tls'}/127.0.0.1:{port}"
        log_dir = tmp / name
        log_dir.mkdir()
        sec = ["--insecure"] if insecure else ["--pki", pki]
        extra = [*sec, "--prefix", PREFIX]
        self.router: RouterProcess = (RouterProcess(self.ep, log_dir, extra=extra) if variant is None
                                      else VariantRouter(self.ep, log_dir, variant, extra))
        self.peer: Peer | None = None
        self.session: zenoh.Session | None = None
        self.sub: Any = None
        self.opens: list[tuple[float, float]] = []  # (config + checks, zenoh.open) seconds
        self.peer_open_s = 0.0
        self.rx: list[tuple[int, int]] = []
        self.cv = threading.Condition()
        self.res: dict[str, dict[str, Any]] = {
            k: {"lat_ns": [], "cpu_s": 0.0, "cpu_ticks_s": 0.0, "wall_s": 0.0, "pub_s": 0.0, "msgs": 0, "sent": 0,
                "received": 0} for k in ("cmd", "pub100", "flat")}
        # The router's CPU while the other configurations are measured: its idle cost, taken off its own phases.
        self.idle_cpu_s = 0.0
        self.idle_s = 0.0

    def bus(self) -> BusConfig:
        return BusConfig(prefix=PREFIX, connect=[self.ep], pki=self.pki, insecure=self.insecure)

    def open_once(self) -> zenoh.Session:
        b = self.bus()
        t0 = time.perf_counter()
        cfg = zenoh_config(b.zenoh, b.connect, role="task", pki=b.pki, insecure=b.insecure)
        t1 = time.perf_counter()
        s = zenoh.open(cfg)
        self.opens.append((t1 - t0, time.perf_counter() - t1))
        return s

    def attach(self) -> None:
        self.session = self.open_once()

        def on_state(sample: zenoh.Sample) -> None:  # one append: the latency, taken at arrival
            now = time.monotonic_ns()
            seq, sent = HEADER.unpack_from(sample.payload.to_bytes())
            with self.cv:
                self.rx.append((seq, now - sent))
                self.cv.notify_all()

        self.sub = self.session.declare_subscriber(STATE, on_state)
        if wait_alive(self.session, [KEYS.alive("motors")], 20.0):
            raise RuntimeError(f"{self.name}: the motors peer's token never reached task")

    def check_acl(self) -> None:
        """The configuration is what it says: a `monitor` may command the motors only without the ACL."""
        b = BusConfig(prefix=PREFIX, connect=[self.ep], pki=self.pki, insecure=self.insecure)
        s = open_session(b, "monitor")
        try:
            answered = any(rep.ok is not None for rep in s.get(CMD, payload=b"ping", timeout=0.5))
        finally:
            s.close()
        if answered == self.acl:
            raise RuntimeError(f"{self.name}: a monitor's command was {'answered' if answered else 'dropped'}: "
                               f"the router {'lacks' if self.acl else 'has'} an access control")

    def ping(self, n: int, record: bool = True) -> None:
        """`n` commands one after the other, each timed from the get to its reply's arrival."""
        assert self.session is not None
        lat: list[int] = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            got = 0
            for rep in self.session.get(CMD, payload=b"ping", timeout=5.0,
                                        consolidation=zenoh.ConsolidationMode.NONE):
                if rep.ok is not None and not got:
                    got = time.perf_counter_ns() - t0
            if not got:
                raise RuntimeError(f"{self.name}: no reply to a ping (is the ACL denying task or motors?)")
            lat.append(got)
        if record:
            r = self.res["cmd"]
            r["lat_ns"] += lat
            r["msgs"] += n

    def stream(self, kind: str, rate_hz: float, seconds: float) -> None:
        """One publishing job on the peer; waits for its samples (until none has come for 0.5 s)."""
        assert self.session is not None
        with self.cv:
            self.rx = []
        job = json.dumps({"rate_hz": rate_hz, "seconds": seconds}).encode()
        done: dict[str, Any] = {}
        for rep in self.session.get(CMD, payload=job, timeout=seconds + 30.0,
                                    consolidation=zenoh.ConsolidationMode.NONE):
            if rep.ok is not None:
                done = json.loads(rep.ok.payload.to_bytes())
        if not done:
            raise RuntimeError(f"{self.name}: the publishing job was not answered")
        with self.cv:
            while len(self.rx) < done["sent"]:
                had = len(self.rx)
                self.cv.wait(0.5)
                if len(self.rx) == had:  # the rest was dropped (the registry's DROP delivery)
                    break
            rx, self.rx = self.rx, []
        r = self.res[kind]
        r["msgs"] += len(rx)  # what went through the router (a publisher's own drops never reached it)
        r["sent"] += done["sent"]
        r["received"] += len(rx)
        r["pub_s"] += done["seconds"]
        r["lat_ns"] += [d for _, d in rx]

    def close(self) -> None:
        if self.sub is not None:
            self.sub.undeclare()
        if self.session is not None:
            self.session.close()
        if self.peer is not None:
            self.peer.stop()
        self.router.stop()

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"desc": self.desc, "endpoint_scheme": self.ep.split("/")[0], "acl": self.acl,
                               "session_open_ms": {
                                   "zenoh_open": stats_ms([o[1] for o in self.opens], 1e3),
                                   "config_and_checks": stats_ms([o[0] for o in self.opens], 1e3),
                                   "peer_total": self.peer_open_s * 1e3}}
        idle_rate = self.idle_cpu_s / max(1e-9, self.idle_s)
        out["router_idle_cpu_share"] = idle_rate
        for kind, r in self.res.items():
            n = max(1, r["msgs"])
            m = {**stats_ms(r["lat_ns"]), "messages": r["msgs"], "wall_s": r["wall_s"],
                 # net of the router's idle CPU over the same time; per message that went through it
                 "router_cpu_ms_per_1000": 1e6 * (r["cpu_s"] - idle_rate * r["wall_s"]) / n,
                 "router_cpu_ms_per_1000_raw": 1e6 * r["cpu_s"] / n,
                 "router_cpu_ms_per_1000_raw_stat_ticks": 1e6 * r["cpu_ticks_s"] / n,
                 "router_cpu_s": r["cpu_s"], "router_cpu_stat_s": r["cpu_ticks_s"]}
            if kind == "cmd":
                m["per_s"] = r["msgs"] / max(1e-9, r["wall_s"])
            else:
                m.update(sent=r["sent"], received=r["received"], lost=r["sent"] - r["received"],
                         publish_s=r["pub_s"], per_s=r["received"] / max(1e-9, r["pub_s"]),
                         router_cpu_share_while_publishing=r["cpu_s"] / max(1e-9, r["pub_s"]))
            out[kind] = m
        return out


def measured(setups: list[Setup], active: Setup, kind: str, run: Any) -> None:
    """Run one phase of `active`, charging each router's CPU over it to the phase (active) or to idle (others)."""
    before = [cpu_s(su.router.proc.pid) for su in setups]
    t0 = time.monotonic()
    run()
    wall = time.monotonic() - t0
    for su, (ticks0, ns0) in zip(setups, before, strict=True):
        ticks, ns = cpu_s(su.router.proc.pid)
        if su is active:
            r = su.res[kind]
            r["cpu_s"] += ns - ns0
            r["cpu_ticks_s"] += ticks - ticks0
            r["wall_s"] += wall
        else:
            su.idle_cpu_s += ns - ns0
            su.idle_s += wall


def table(results: dict[str, dict[str, Any]]) -> str:
    lines = [f"{'config':<14} {'open ms p50/max':>16} | {'what':<10} {'p50':>7} {'p90':>7} {'p99':>7} {'max':>7} "
             f"{'msg/s':>7} {'lost':>6} {'cpu ms/1k':>9}"]
    what = {"cmd": "cmd->reply", "pub100": "pub 100Hz", "flat": "pub flat"}
    for name, r in results.items():
        o = r["session_open_ms"]["zenoh_open"]
        for i, kind in enumerate(("cmd", "pub100", "flat")):
            m = r[kind]
            head = f"{name:<14} {o['p50']:>7.1f}/{o['max']:<8.1f}" if i == 0 else f"{'':<14} {'':>16}"
            lost = "" if kind == "cmd" else str(m["lost"])
            lines.append(f"{head} | {what[kind]:<10} {m['p50']:>7.3f} {m['p90']:>7.3f} {m['p99']:>7.3f} "
                         f"{m['max']:>7.2f} {m['per_s']:>7.0f} {lost:>6} {m['router_cpu_ms_per_1000']:>9.1f}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one short round (~15 s)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds over the four configurations (default 3)")
    ap.add_argument("--queries", type=int, default=600, help="pings per configuration per round (default 600)")
    ap.add_argument("--seconds", type=float, default=2.0, help="100 Hz publishing per round (default 2)")
    ap.add_argument("--flat-seconds", type=float, default=1.0, help="flat-out publishing per round (default 1)")
    ap.add_argument("--opens", type=int, default=5, help="task session opens per configuration (default 5)")
    ap.add_argument("--out", default=str(ROOT / "bench/results/tls.json"))
    # The test harness's switch to plain TCP must not turn the TLS configurations into TCP ones.
    os.environ.pop(tls.INSECURE_ENV, None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    logging.getLogger("services.common.bus").setLevel(logging.ERROR)  # the insecure warning, once per open
    if args.quick:
        args.rounds, args.queries, args.seconds, args.flat_seconds, args.opens = 1, 300, 1.0, 0.5, 3
    tmp = Path(tempfile.mkdtemp(prefix="swab-tls-bench-"))
    pki = str(tmp / "pki")
    pkilib.init(pki)
    load_before = os.getloadavg()
    t_run = time.monotonic()
    setups = [Setup(*c, pki=pki, tmp=tmp) for c in CONFIGS]
    try:
        for su in setups:
            su.router.wait_ready()
        for su in setups:
            su.peer = Peer(su.ep, pki, su.insecure)
        for su in setups:
            su.peer_open_s = float(su.peer.ready()["open_s"]) if su.peer else 0.0
        for _ in range(args.opens - 1):  # connection set-up, alternated; the last open is the session kept
            for su in setups:
                su.open_once().close()
        for su in setups:
            su.check_acl()
            su.attach()
            su.ping(50, record=False)  # warm-up: first queries build the routes
        print(f"{len(setups)} routers up; {args.rounds} round(s), load {load_before[0]:.2f}", flush=True)
        for rnd in range(args.rounds):
            order = setups[rnd % len(setups):] + setups[:rnd % len(setups)]
            for su in order:
                measured(setups, su, "cmd", lambda su=su: su.ping(args.queries))
            for su in order:
                measured(setups, su, "pub100", lambda su=su: su.stream("pub100", 100.0, args.seconds))
            for su in order:
                measured(setups, su, "flat", lambda su=su: su.stream("flat", 0.0, args.flat_seconds))
            print(f"  round {rnd + 1}/{args.rounds}: {', '.join(s.name for s in order)}", flush=True)
    finally:
        for su in setups:
            su.close()
    results = {su.name: su.summary() for su in setups}
    base = results["tcp"]
    print()
    print(table(results))
    print("latencies in ms; open = zenoh.open of the task session (TCP or TLS handshake and Zenoh's own);"
          " cpu = router process CPU ms per 1000 messages through it, net of its idle CPU (task/*/schedstat);"
          " flat-out lost: mostly dropped at the publisher (motors/state's DROP delivery)")
    for name, r in results.items():
        if name != "tcp":
            print(f"{name}: cmd->reply p50 {r['cmd']['p50'] - base['cmd']['p50']:+.3f} ms, pub 100 Hz p50 "
                  f"{r['pub100']['p50'] - base['pub100']['p50']:+.3f} ms, open p50 "
                  f"{r['session_open_ms']['zenoh_open']['p50'] - base['session_open_ms']['zenoh_open']['p50']:+.1f}"
                  f" ms (config and identity checks {r['session_open_ms']['config_and_checks']['p50']:.1f} ms"
                  f" vs tcp's {base['session_open_ms']['config_and_checks']['p50']:.1f}) "
                  f"vs tcp; flat-out {r['flat']['per_s'] / base['flat']['per_s']:.0%} of tcp's rate")
    meta = {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "zenoh": importlib.metadata.version("eclipse-zenoh"), "rounds": args.rounds,
            "queries_per_round": args.queries, "pub100_seconds": args.seconds, "flat_seconds": args.flat_seconds,
            "payload_bytes": PAYLOAD_B, "opens": args.opens, "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(), "run_s": time.monotonic() - t_run,
            "when": time.strftime("%Y-%m-%d %H:%M:%S"), "clients": "task in the bench process, motors in a child"}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"bench": "tls", "meta": meta, "results": results}, indent=1) + "\n")
    shutil.rmtree(tmp, ignore_errors=True)  # the throw-away PKI (keys) and the router logs
    print(f"run {meta['run_s']:.0f} s; wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
