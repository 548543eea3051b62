"""Timing jitter that sets the project's margins, idle and with a CPU hog on every core, in one run.

(a) heartbeat inter-arrival at the receiver for a 20 ms publisher (Heartbeat on safety/heartbeat, express,
    real-time priority, as the task runner sends it), received by an actuator-like process;
(b) RateTimer lateness (wake time minus deadline) at 100 Hz and 50 Hz in that process, which publishes a
    2 KB state every cycle (like motors/state) while it receives the heartbeats;
(c) query round trip (get -> reply): served directly from the service thread, and served by a 100 Hz control
    loop that drains its inbox once per cycle (the acknowledged-stop path);
(d) liveliness token loss seen by a subscriber after kill -9 (the socket closes) and after SIGSTOP (a frozen
    process: only the 1 s lease notices).
Every party is its own process on loopback behind a router process (`python -m services.stack.router`).
Prints a table and writes bench/results/jitter.json. docs/timing.md turns the numbers into margins.

  .venv/bin/python bench/jitter.py [--seconds 30] [--queries 1000] [--kills 10] [--hog auto|stress-ng|python]
                                   [--rt] [--table] [--only-hog]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import queue
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common import realtime  # noqa: E402
from services.common.bus import BusConfig, Node, open_session, request  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.launch import RouterProcess  # noqa: E402
from services.common.messages import Reply, Request  # noqa: E402
from services.common.rate import RateTimer  # noqa: E402
from services.common.runtime import stop_on_signals  # noqa: E402
from services.interfaces.safety import Heartbeat  # noqa: E402

PREFIX = "jitter"
KEYS = Keys(PREFIX)
ECHO = f"{PREFIX}/bench/echo"
STATE = KEYS.motors_state  # a registered key (the bus refuses others), with the delivery of motors/state
HEARTBEAT_S = 0.02
RT_PRIORITY = 10  # SCHED_FIFO priority of every party in the `hog+rt` condition (--rt)
# --table: each role at the priority of the service it stands for (services/common/realtime.PRIORITIES), set
# by the role process itself at start-up as the services do; the bench process sends the stops (the task).
TABLE_ROLE = {"heartbeat": "task", "actuator": "motors", "replier": "motors", "victim": "motors"}
TABLE_ENV = "SWAB_JITTER_TABLE"


class Echo(Request, kw_only=True):
    pass


class EchoReply(Reply, kw_only=True):
    pass


def stats_ms(values_s: list[float]) -> dict[str, float]:
    a = np.asarray(values_s, dtype=float) * 1e3
    if a.size == 0:
        return {"n": 0}
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"n": int(a.size), "p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(a.max())}


# --- roles: each runs in its own process ---------------------------------------------------------------
def _node(name: str, ep: str) -> Node:
    return Node(name, BusConfig(prefix=PREFIX, connect=[ep]))


def role_actuator(ep: str, hz: float, seconds: float) -> None:
    """Receives heartbeats (raw callback: one append) while a RateTimer loop publishes a state per cycle."""
    stop = threading.Event()
    stop_on_signals(stop)
    node = _node("bench-actuator", ep)
    arrivals: list[float] = []
    try:
        node.on_sample(KEYS.safety_heartbeat, lambda _s: arrivals.append(time.monotonic()))
        payload = os.urandom(1024).hex().encode()  # ~2 KB, the size of a MotorState
        print("READY", flush=True)
        timer = RateTimer(hz, stop)
        late: list[float] = []
        end = time.monotonic() + seconds
        while timer.wait() and time.monotonic() < end:
            # Lateness of this wake-up against the deadline the timer aimed at (its own schedule).
            late.append(time.monotonic() - (timer._start + timer._k * timer.period_s))
            node.publish_raw(STATE, payload)
        gaps = np.diff(arrivals[5:]).tolist()  # the first beats include the publisher's start-up
        print("RESULT " + json.dumps({"late_s": late, "overruns": timer.overruns, "gaps_s": gaps,
                                      "beats": len(arrivals)}), flush=True)
    finally:
        node.close()


def role_heartbeat(ep: str) -> None:
    """Beats every 20 ms from a RateTimer thread until SIGTERM, like the task runner's heartbeat thread."""
    stop = threading.Event()
    stop_on_signals(stop)
    node = _node("bench-task", ep)
    try:
        print("READY", flush=True)
        timer = RateTimer(1.0 / HEARTBEAT_S, stop)
        while timer.wait():
            node.publish(KEYS.safety_heartbeat, Heartbeat(stamp_ns=time.time_ns(), seq=node.seq("hb"), client="task"))
    finally:
        node.close()


def role_replier(ep: str, hz: float) -> None:
    """Serves `echo`: straight from a blocking inbox (hz 0) or once per cycle of a `hz` control loop."""
    stop = threading.Event()
    stop_on_signals(stop)
    node = _node("bench-replier", ep)
    try:
        node.queryable(ECHO, "echo")

        def serve(q: zenoh.Query) -> None:
            node.serve(q, Echo, lambda r: EchoReply(id=r.id, stamp_ns=time.time_ns(), seq=node.seq(ECHO)))

        print("READY", flush=True)
        if hz == 0:
            while not stop.is_set():
                try:
                    serve(node.inbox.get(timeout=0.2).item)
                except queue.Empty:
                    continue
        else:
            timer = RateTimer(hz, stop)
            while timer.wait():
                while not node.inbox.empty():
                    serve(node.inbox.get_nowait().item)
    finally:
        node.close()


def role_victim(ep: str, name: str) -> None:
    """Declares `alive/<name>` and runs a 100 Hz publishing loop until it is killed or frozen."""
    stop = threading.Event()
    stop_on_signals(stop)
    node = _node(name, ep)
    try:
        node.announce()
        print("READY", flush=True)
        timer = RateTimer(100.0, stop)
        while timer.wait():
            node.publish_raw(STATE, b"x" * 512)
    finally:
        node.close()


# --- orchestration --------------------------------------------------------------------------------------
class Child:
    """A role process; `line(prefix)` waits for one of its stdout lines without blocking forever."""

    def __init__(self, *args: str, rt: bool | str = False) -> None:
        prio = ["chrt", "-f", str(RT_PRIORITY)] if rt is True else []
        env = {**os.environ, TABLE_ENV: "1"} if rt == "table" else {k: v for k, v in os.environ.items()
                                                                     if k != TABLE_ENV}
        self.proc = subprocess.Popen([*prio, sys.executable, str(Path(__file__).resolve()), "--role", *args],
                                     cwd=ROOT, stdout=subprocess.PIPE, bufsize=0, env=env)
        self._buf = b""
        self.label = " ".join(args[:1])

    def line(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        assert self.proc.stdout is not None
        while True:
            while b"\n" in self._buf:
                ln, self._buf = self._buf.split(b"\n", 1)
                if ln.startswith(prefix.encode()):
                    return ln.decode()[len(prefix):].strip()
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.proc.stdout], [], [], left)[0]:
                raise RuntimeError(f"{self.label}: no {prefix} line within {timeout_s} s")
            chunk = os.read(self.proc.stdout.fileno(), 1 << 20)
            if not chunk:
                raise RuntimeError(f"{self.label}: exited ({self.proc.wait()}) before {prefix}")
            self._buf += chunk

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc.wait()


class Hog:
    """One CPU hog per core: `stress-ng --cpu N` when installed, else N busy Python loops (each quits when
    its parent is gone, so a killed bench leaves none)."""

    def __init__(self, kind: str = "auto") -> None:
        self.n = os.cpu_count() or 1
        use_stress = kind == "stress-ng" or (kind == "auto" and shutil.which("stress-ng"))
        if use_stress:
            self.what = f"stress-ng --cpu {self.n}"
            self.procs = [subprocess.Popen(["stress-ng", "--cpu", str(self.n), "--timeout", "3600s", "-q"])]
        else:
            self.what = f"{self.n} x python busy loop"
            loop = ("import os\np = os.getppid()\nwhile os.getppid() == p:\n"
                    "    for _ in range(2_000_000):\n        pass\n")
            self.procs = [subprocess.Popen([sys.executable, "-c", loop]) for _ in range(self.n)]

    def stop(self) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def measure(ep: str, seconds: float, queries: int, kills: int, rt: bool | str = False) -> dict[str, object]:
    out: dict[str, object] = {"loadavg_before": os.getloadavg()}
    for hz in (100.0, 50.0):
        hb = Child("heartbeat", ep, rt=rt)  # beating before the receiver's window opens
        hb.line("READY", 30)
        act = Child("actuator", ep, str(hz), str(seconds), rt=rt)
        try:
            act.line("READY", 30)
            res = json.loads(act.line("RESULT", seconds + 60))
        finally:
            hb.stop()
            act.stop()
        expected = int(seconds / HEARTBEAT_S) - 5
        out[f"heartbeat_gap_{hz:.0f}hz"] = {**stats_ms(res["gaps_s"]), "lost": max(0, expected - len(res["gaps_s"]))}
        out[f"ratetimer_late_{hz:.0f}hz"] = {**stats_ms(res["late_s"]), "overruns": res["overruns"]}
    session = open_session(BusConfig(prefix=PREFIX, connect=[ep]))
    try:
        for label, hz in (("query_rtt_direct", 0.0), ("query_rtt_100hz_loop", 100.0)):
            rep = Child("replier", ep, str(hz), rt=rt)
            rep.line("READY", 30)
            try:
                rtt, fails = [], 0
                timer = RateTimer(50.0, threading.Event())
                for i in range(queries):
                    timer.wait()
                    t0 = time.perf_counter()
                    try:
                        request(session, ECHO, Echo(id=f"q{i}", stamp_ns=time.time_ns(), seq=i), EchoReply, 1.0)
                        rtt.append(time.perf_counter() - t0)
                    except Exception:
                        fails += 1
            finally:
                rep.stop()
            out[label] = {**stats_ms(rtt[5:]), "failed": fails}
        out.update(token_loss(session, ep, kills, rt))
    finally:
        session.close()
    # The machine is shared: the 1-minute load at the end is about the phase's mean run queue.
    out["loadavg_after"] = os.getloadavg()
    return out


def token_loss(session: zenoh.Session, ep: str, kills: int, rt: bool | str) -> dict[str, object]:
    events: dict[str, dict[str, float]] = {}
    cv = threading.Condition()

    def on_token(s: zenoh.Sample) -> None:
        with cv:
            kind = "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE"
            events.setdefault(str(s.key_expr), {})[kind] = time.monotonic()
            cv.notify_all()

    def seen(key: str, kind: str) -> bool:
        return kind in events.get(key, {})

    sub = session.liveliness().declare_subscriber(KEYS.alive("*"), on_token)
    res: dict[str, object] = {}
    try:
        for sig, n in ((signal.SIGKILL, kills), (signal.SIGSTOP, max(1, kills // 2))):
            dts = []
            for i in range(n):
                name = f"victim-{sig.name.lower()}-{i}"
                key = KEYS.alive(name)
                v = Child("victim", ep, name, rt=rt)
                try:
                    v.line("READY", 30)
                    with cv:
                        if not cv.wait_for(functools.partial(seen, key, "PUT"), 10):
                            print(f"  {name}: its token never arrived (counted as missed)", flush=True)
                            continue
                        t0 = time.monotonic()
                        os.kill(v.proc.pid, sig)
                        if cv.wait_for(functools.partial(seen, key, "DELETE"), 10):
                            dts.append(events[key]["DELETE"] - t0)
                finally:
                    v.proc.kill()
                    v.proc.wait()
            res[f"token_loss_{sig.name.lower()}"] = {**stats_ms(dts), "missed": n - len(dts)}
    finally:
        sub.undeclare()
    return res


def measure_rt(router: RouterProcess, ep: str, args: argparse.Namespace) -> dict[str, object]:
    """`measure` with the router's threads, this process's new threads and every role at SCHED_FIFO."""
    subprocess.run(["chrt", "-a", "-f", "-p", str(RT_PRIORITY), str(router.proc.pid)], check=True)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
    try:
        return measure(ep, args.seconds, args.queries, args.kills, rt=True)
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        subprocess.run(["chrt", "-a", "-o", "-p", "0", str(router.proc.pid)], check=True)


def measure_table(router: RouterProcess, ep: str, args: argparse.Namespace) -> dict[str, object]:
    """`measure` with the project's own real-time table: router, actuators, task at their SCHED_RR priorities."""
    subprocess.run(["chrt", "-a", "-r", "-p", str(realtime.PRIORITIES["router"]), str(router.proc.pid)], check=True)
    realtime.apply("task")  # every thread of this process, Zenoh's runtime included: it sends the stops
    try:
        return measure(ep, args.seconds, args.queries, args.kills, rt="table")
    finally:
        for tid in os.listdir("/proc/self/task"):
            os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
        subprocess.run(["chrt", "-a", "-o", "-p", "0", str(router.proc.pid)], check=True)


ROWS = [
    ("heartbeat_gap_100hz", "heartbeat inter-arrival, 20 ms beats (100 Hz receiver)"),
    ("heartbeat_gap_50hz", "heartbeat inter-arrival, 20 ms beats (50 Hz receiver)"),
    ("ratetimer_late_100hz", "RateTimer lateness at 100 Hz, publishing"),
    ("ratetimer_late_50hz", "RateTimer lateness at 50 Hz, publishing"),
    ("query_rtt_direct", "query round trip, served directly"),
    ("query_rtt_100hz_loop", "query round trip, served by a 100 Hz loop"),
    ("token_loss_sigkill", "token loss seen after kill -9"),
    ("token_loss_sigstop", "token loss seen after SIGSTOP (lease 1 s)"),
]


NOTES = ("overruns", "failed", "missed", "lost")


def table(results: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = [f"{'measurement (ms)':<56} {'load':<9} {'n':>6} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}  notes"]
    for key, label in ROWS:
        for cond, res in results.items():
            r = res.get(key, {})
            if not r or not r.get("n"):
                lines.append(f"{label:<56} {cond:<9} {'-':>6}")
                continue
            notes = ", ".join(f"{k} {int(v)}" for k, v in r.items() if k in NOTES and v)
            lines.append(f"{label:<56} {cond:<9} {r['n']:>6} {r['p50']:>8.2f} {r['p99']:>8.2f} {r['p99.9']:>8.2f} "
                         f"{r['max']:>8.2f}  {notes}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=30.0, help="per timer/heartbeat run (default 30)")
    ap.add_argument("--queries", type=int, default=1000, help="per query variant (default 1000)")
    ap.add_argument("--kills", type=int, default=10, help="kill -9 victims (half as many SIGSTOP) (default 10)")
    ap.add_argument("--hog", choices=["auto", "stress-ng", "python"], default="auto")
    ap.add_argument("--rt", action="store_true",
                    help="also measure under the hog with every party (router included) at SCHED_FIFO (needs root)")
    ap.add_argument("--table", action="store_true",
                    help="also measure under the hog with the project's real-time table in force "
                         "(services/common/realtime.py: SCHED_RR router 30, actuators 20, task 15; needs root)")
    ap.add_argument("--only-hog", action="store_true", help="skip the idle condition (a quicker run)")
    ap.add_argument("--out", default=str(ROOT / "bench/results/jitter.json"))
    args = ap.parse_args()
    if args.role:
        role, *rest = args.role
        if os.environ.get(TABLE_ENV) == "1":
            realtime.apply(TABLE_ROLE[role])  # before its Zenoh session, as a service does
        {"actuator": lambda: role_actuator(rest[0], float(rest[1]), float(rest[2])),
         "heartbeat": lambda: role_heartbeat(rest[0]), "replier": lambda: role_replier(rest[0], float(rest[1])),
         "victim": lambda: role_victim(rest[0], rest[1])}[role]()
        return 0
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    router = RouterProcess(ep, tempfile.mkdtemp(prefix="swab-jitter-"))
    results: dict[str, dict[str, object]] = {}
    hog_what = ""
    try:
        router.wait_ready()
        # The router sets its own real-time priority (realtime.apply("router")): plain scheduling for the
        # conditions without real-time, so they stay comparable with the runs before the table existed.
        subprocess.run(["chrt", "-a", "-o", "-p", "0", str(router.proc.pid)], check=True)
        if not args.only_hog:
            print(f"idle: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f} ...", flush=True)
            results["idle"] = measure(ep, args.seconds, args.queries, args.kills)
        hog = Hog(args.hog)
        hog_what = hog.what
        try:
            print(f"hog ({hog.what}) ...", flush=True)
            results["hog"] = measure(ep, args.seconds, args.queries, args.kills)
            if args.rt:
                print(f"hog+rt (SCHED_FIFO {RT_PRIORITY}) ...", flush=True)
                results["hog+rt"] = measure_rt(router, ep, args)
            if args.table:
                print("hog+table (SCHED_RR, services/common/realtime.PRIORITIES) ...", flush=True)
                results["hog+table"] = measure_table(router, ep, args)
        finally:
            hog.stop()
    finally:
        router.stop()
    meta = {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "hog": hog_what, "seconds": args.seconds, "queries": args.queries, "kills": args.kills,
            "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=1) + "\n")
    print(table(results))  # type: ignore[arg-type]
    for cond, res in results.items():
        print(f"{cond}: load average (1/5/15 min) before {res['loadavg_before']}, after {res['loadavg_after']}")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
