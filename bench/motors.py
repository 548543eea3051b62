"""Motors service benchmark: control rate and jitter at 100/500 Hz, command-to-state vs raw Zenoh latency,
and the serial link's exchange times idle and under CPU load.

Runs the real service (`python -m services.motors`, sim backend) as a process behind an embedded router on
loopback, observes it through the bus only, and writes bench/results/motors.json. Takes about 30 s.
The serial part runs the serial backend at 100 Hz against the emulated controller in its own process
(`python -m tests.motor_emulator`, as firmware would be), first idle, then with two busy-looping Python
processes hogging the CPUs: the reply timeout of configs/real/motors.toml is derived from it.

  .venv/bin/python bench/motors.py [--seconds 4] [--commands 60] [--only rate|serial]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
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

from benchutil import free_port  # noqa: E402

from services.common.bus import request, wait_alive, zenoh_config  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.launch import ServiceProcess, open_router  # noqa: E402
from services.common.messages import decode, encode  # noqa: E402
from services.common.rate import RateTimer  # noqa: E402
from services.interfaces.motors import Enable, Hold, Home, MotorReply, MotorState, MotorStatus, Move  # noqa: E402
from services.interfaces.safety import Heartbeat  # noqa: E402

KEYS = Keys("swab")
CLIENT = "bench"




def pct(v: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(v), q)) if len(v) else float("nan")


class States:
    """Every motor state with its local receive time (time.time_ns, same host as the service)."""

    def __init__(self, s: zenoh.Session) -> None:
        self.items: list[tuple[int, MotorState]] = []
        self.size = 0
        self.cv = threading.Condition()
        self.sub = s.declare_subscriber(KEYS.motors_state, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        t = time.time_ns()
        data = sample.payload.to_bytes()
        self.size = len(data)
        st = decode(data, MotorState)
        with self.cv:
            self.items.append((t, st))
            self.cv.notify_all()

    def mark(self) -> int:
        with self.cv:
            return len(self.items)

    def wait(self, pred, timeout: float = 5.0, start: int | None = None) -> tuple[int, MotorState]:
        with self.cv:
            start = len(self.items) if start is None else start
            ok = self.cv.wait_for(lambda: any(pred(st) for _, st in self.items[start:]), timeout)
            if not ok:
                raise TimeoutError("state not seen")
            return next((t, st) for t, st in self.items[start:] if pred(st))


def config_for(rate: float, tmp: Path) -> Path:
    text = (ROOT / "configs/motors.toml").read_text()
    text = text.replace("rate_hz = 100.0", f"rate_hz = {rate}", 1)
    text = text.replace('robot = "configs/robot.toml"', f'robot = "{ROOT / "configs/robot.toml"}"', 1)
    text = text.replace("deadman_s = 0.1", "deadman_s = 5.0", 1)  # the bench client beats at 20 Hz
    # Every cycle's state, also at rest (the rate and jitter are measured from the states' stamps).
    text = text.replace("idle_state_hz = 10.0", f"idle_state_hz = {rate}", 1)
    p = tmp / f"motors-{int(rate)}.toml"
    p.write_text(text)
    return p


def bench_rate(s: zenoh.Session, endpoint: str, rate: float, seconds: float, n_cmd: int, tmp: Path) -> dict:
    period = 1.0 / rate
    sp = ServiceProcess("motors", config_for(rate, tmp), endpoint, log_dir=tmp)
    states = States(s)
    try:
        if wait_alive(s, [KEYS.alive("motors")], 20.0):
            raise RuntimeError(f"motors not alive:\n{sp.output()}")
        states.wait(lambda st: True)
        n = [0]

        def cmd(typ: type, **kw: object) -> MotorReply:
            n[0] += 1
            c = typ(id=f"b{int(rate)}-{n[0]}", stamp_ns=time.time_ns(), seq=n[0], client=CLIENT, **kw)
            return request(s, KEYS.motors_cmd, c, MotorReply, timeout_s=5.0)

        cmd(Enable)
        cmd(Home)
        states.wait(lambda st: st.homed and st.status is MotorStatus.IDLE)
        # 1) Rate and jitter from the cycle stamps (taken at each cycle's start, service clock).
        with states.cv:
            k0 = len(states.items)
        time.sleep(seconds)
        with states.cv:
            window = [st for _, st in states.items[k0:]]
        stamps = np.array([st.stamp_ns for st in window], dtype=np.int64)
        seqs = np.array([st.seq for st in window])
        dt = np.diff(stamps) * 1e-9
        jitter_us = np.abs(dt - period) * 1e6
        lost = int(seqs[-1] - seqs[0] + 1 - len(seqs))
        # 2) Command-to-state latency: query sent -> first state showing the command active.
        home = [m.cable_mm for m in window[-1].motors]
        lat_state, lat_reply = [], []
        rng = np.random.default_rng(0)
        for k in range(n_cmd):
            goal = list(home)
            goal[0] += 0.5 if k % 2 == 0 else 0.0
            time.sleep(float(rng.uniform(0.0, period)))  # a random phase against the control cycle
            mark = states.mark()
            t0 = time.time_ns()
            rep = cmd(Move, target_mm=goal, duration_s=0.2)
            t1 = time.time_ns()
            t2, _ = states.wait(lambda st, rid=rep.id: st.active_cmd_id == rid, start=mark)
            lat_reply.append((t1 - t0) * 1e-6)
            lat_state.append((t2 - t0) * 1e-6)
            cmd(Hold)
            states.wait(lambda st: st.status is MotorStatus.IDLE)
        overruns = window[-1].overruns
        state_bytes = states.size
    finally:
        states.sub.undeclare()
        rc = sp.stop()
    return {
        "rate_hz": rate,
        "achieved_hz": float((len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9)),
        "cycles": len(stamps),
        "states_lost_on_bus": lost,
        "overruns": overruns,
        "period_p50_ms": pct(dt * 1e3, 50),
        "jitter_p50_us": pct(jitter_us, 50),
        "jitter_p99_us": pct(jitter_us, 99),
        "jitter_max_us": float(jitter_us.max()),
        "cmd_to_state_p50_ms": pct(lat_state, 50),
        "cmd_to_state_p99_ms": pct(lat_state, 99),
        "cmd_reply_p50_ms": pct(lat_reply, 50),
        "cmd_reply_p99_ms": pct(lat_reply, 99),
        "state_bytes": state_bytes,
        "service_exit_code": rc,
    }


def bench_raw_zenoh(endpoint: str, payload_bytes: int, n: int) -> dict:
    """put -> subscriber callback between two client sessions through the same router."""
    cfg = ROOT / "configs/zenoh/client.json5"
    a = zenoh.open(zenoh_config(cfg, connect=[endpoint]))
    b = zenoh.open(zenoh_config(cfg, connect=[endpoint]))
    got: dict[int, int] = {}
    ev = threading.Event()

    def on(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        got[int(data[:12])] = time.perf_counter_ns()
        ev.set()

    key = KEYS.prefix + "/bench/raw"
    sub = b.declare_subscriber(key, on)
    pub = a.declare_publisher(key)
    try:
        pad = b"x" * max(0, payload_bytes - 12)
        for _ in range(100):  # until the route exists
            ev.clear()
            pub.put(b"%012d" % 10**11 + pad)
            if ev.wait(0.05):
                break
        sent: dict[int, int] = {}
        for i in range(n):
            sent[i] = time.perf_counter_ns()
            pub.put(b"%012d" % i + pad)
            time.sleep(0.002)
        time.sleep(0.1)
        lat = [(got[i] - sent[i]) * 1e-6 for i in sent if i in got]
    finally:
        pub.undeclare()
        sub.undeclare()
        a.close()
        b.close()
    return {"payload_bytes": payload_bytes, "samples": len(lat), "lost": n - len(lat),
            "put_to_receive_p50_ms": pct(lat, 50), "put_to_receive_p99_ms": pct(lat, 99)}


def bench_serial(seconds: float, hogs: int, timeout_s: float = 2.0, rate: float = 100.0) -> dict:
    """Exchange times (MOVE out, ST back) of the serial backend at `rate` against the emulator process.

    With the default timeout (far above anything seen) it measures the whole distribution; with a real
    one it counts the exchanges that would fail (`timeouts`) and the replies found only after the deadline
    because this process had not run (`late_reads`, which do not fail).
    """
    from services.motors.backends.serial import SerialBackend
    from services.motors.config import SerialBackendConfig, axes, load_config

    emu = subprocess.Popen([sys.executable, "-m", "tests.motor_emulator"], cwd=ROOT, stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True)
    hog = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(hogs)]
    times: list[float] = []
    gaps: list[float] = []
    try:
        assert emu.stdout is not None
        port = emu.stdout.readline().strip()
        ax = axes(load_config(str(ROOT / "configs/motors.toml")).motors)
        be = SerialBackend(SerialBackendConfig(port=port, reply_timeout_s=timeout_s, max_failures=100,
                                               controller_watchdog_ms=10_000), ax)
        be.connect()
        be.enable()
        pos = be.read_state().position_steps
        timer = RateTimer(rate, threading.Event())
        last = None
        end = time.monotonic() + seconds
        while time.monotonic() < end and timer.wait():
            now = time.monotonic()
            if last is not None:
                gaps.append(now - last)
            last = now
            t0 = time.perf_counter()
            be.send_command(pos, 1.0 / rate, pos)
            times.append(time.perf_counter() - t0)
        stats = dict(be.stats)
        be.disconnect()
    finally:
        for h in hog:
            h.kill()
            h.wait()
        if emu.stdin is not None:
            emu.stdin.close()
        emu.wait(timeout=10)
    ms = np.array(times) * 1e3
    return {"hogs": hogs, "timeout_ms": timeout_s * 1e3, "rate_hz": rate, "exchanges": len(ms),
            "timeouts": stats["timeouts"], "late_reads": stats["late_reads"],
            "reply_p50_ms": pct(ms, 50), "reply_p99_ms": pct(ms, 99), "reply_p999_ms": pct(ms, 99.9),
            "reply_max_ms": float(ms.max()), "cycle_gap_max_ms": float(max(gaps) * 1e3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="rate/jitter window per rate")
    ap.add_argument("--commands", type=int, default=60, help="command-to-state samples per rate")
    ap.add_argument("--serial-seconds", type=float, default=20.0, help="serial exchange window per load level")
    ap.add_argument("--only", choices=["rate", "serial"], help="run one part only")
    ap.add_argument("--out", default=str(ROOT / "bench/results/motors.json"))
    args = ap.parse_args(argv)
    t_start = time.monotonic()
    if args.only == "serial":
        return run_serial(args.serial_seconds, str(Path(args.out).with_name("motors-serial.json")))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    s = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[endpoint]))
    token = s.liveliness().declare_token(KEYS.alive(CLIENT))
    hb_stop = threading.Event()

    def beat() -> None:
        k = 0
        while not hb_stop.wait(0.05):
            s.put(KEYS.safety_heartbeat, encode(Heartbeat(stamp_ns=time.time_ns(), seq=k, client=CLIENT)))
            k += 1

    hb = threading.Thread(target=beat, daemon=True)
    hb.start()
    try:
        with tempfile.TemporaryDirectory(prefix="bench-motors-") as d:
            rates = [bench_rate(s, endpoint, r, args.seconds, args.commands, Path(d)) for r in (100.0, 500.0)]
        raw = bench_raw_zenoh(endpoint, int(rates[0]["state_bytes"]), 1000)  # a MotorState's size
    finally:
        hb_stop.set()
        hb.join()
        token.undeclare()
        s.close()
        router.close()
    out = {
        "host": {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()},
        "backend": "sim",
        "rates": rates,
        "raw_zenoh": raw,
        "wall_s": time.monotonic() - t_start,
    }
    print(f"\nmotors service benchmark (sim backend, loopback, {out['host']['cpus']} CPUs)\n")
    cols = ["rate_hz", "achieved_hz", "overruns", "jitter_p50_us", "jitter_p99_us", "cmd_to_state_p50_ms",
            "cmd_to_state_p99_ms", "cmd_reply_p50_ms"]
    print(" | ".join(f"{c:>19}" for c in cols))
    for r in rates:
        print(" | ".join(f"{r[c]:>19.3f}" if isinstance(r[c], float) else f"{r[c]:>19}" for c in cols))
    print(f"\nraw zenoh put->receive ({raw['payload_bytes']} B, client->router->client): "
          f"p50 {raw['put_to_receive_p50_ms']:.3f} ms, p99 {raw['put_to_receive_p99_ms']:.3f} ms")
    print("cmd_to_state: query sent -> first state showing the command active; it includes the wait for the\n"
          "next control cycle (commands are applied at a cycle's start: up to one period).")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out} in {out['wall_s']:.1f} s")
    if args.only is None:
        return run_serial(args.serial_seconds, str(Path(args.out).with_name("motors-serial.json")))
    return 0


def run_serial(seconds: float, out_path: str) -> int:
    # The distribution idle and under load, then the configured timeout (and the old 20 ms) under load.
    from services.motors.config import load_config

    real = load_config(str(ROOT / "configs/real/motors.toml")).backend
    timeout = getattr(real, "reply_timeout_s", 0.05)
    runs = [bench_serial(seconds, 0), bench_serial(seconds, 2), bench_serial(seconds, 2, timeout),
            bench_serial(seconds, 2, 0.02)]
    print(f"\nserial backend vs emulated controller (own process), {seconds:.0f} s at 100 Hz per load level\n")
    cols = ["hogs", "timeout_ms", "exchanges", "timeouts", "late_reads", "reply_p50_ms", "reply_p99_ms",
            "reply_p999_ms", "reply_max_ms", "cycle_gap_max_ms"]
    print(" | ".join(f"{c:>13}" for c in cols))
    for r in runs:
        print(" | ".join(f"{r[c]:>13.3f}" if isinstance(r[c], float) else f"{r[c]:>13}" for c in cols))
    out = {"host": {"python": platform.python_version(), "cpus": os.cpu_count(), "load": os.getloadavg()},
           "serial": runs}
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    Path(out_path).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
