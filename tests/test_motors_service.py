"""The motors service as a process over Zenoh: commands, rejections, e-stop within one cycle, deadman."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.common.bus import RequestError, request
from services.common.keys import Keys
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.kinematics import Setpoint
from services.interfaces.motors import (
    DoneReason,
    Enable,
    EventKind,
    Home,
    MotorCommand,
    MotorEvent,
    MotorReply,
    MotorState,
    MotorStatus,
    Move,
    Profile,
    Trajectory,
)
from services.interfaces.safety import EStop, Heartbeat
from services.robot_model import model as kin
from services.robot_model.robot import load_model

from .clients import Heartbeats
from .conftest import ROOT
from .latch_client import assert_bad_clears_refused, old_clear_fault, one_clear, wait_released

pytestmark = pytest.mark.integration

MODEL = load_model(ROOT / "configs/robot.toml")
HOME = [float(v) for v in kin.cable_lengths(MODEL, np.zeros(4))]
PERIOD_S = 0.01


def target(alpha: list[float]) -> list[float]:
    return [float(v) for v in kin.cable_lengths(MODEL, alpha)]


# The clients of these tests are threads of a test process on a loaded machine, which can be starved for
# longer than the 0.1 s deadman; tests about something else run the service with this one. The deadman
# has its own tests, at the configured 0.1 s.
LENIENT_DEADMAN_S = 1.0


def motors_config(tmp_path: Path, deadman_s: float = LENIENT_DEADMAN_S, rate_hz: float = 100.0) -> Path:
    text = (ROOT / "configs/motors.toml").read_text()
    for old, new in (("deadman_s = 0.1", f"deadman_s = {deadman_s}"), ("rate_hz = 100.0", f"rate_hz = {rate_hz}"),
                     ('robot = "configs/robot.toml"', f'robot = "{ROOT / "configs/robot.toml"}"')):
        assert old in text
        text = text.replace(old, new, 1)
    cfg = tmp_path / f"motors-{deadman_s}-{rate_hz}.toml"
    cfg.write_text(text)
    return cfg


class Watch:
    """Every motor state and event, with waits on predicates (no sleeps)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.states: list[MotorState] = []
        self.events: list[MotorEvent] = []
        self.cv = threading.Condition()
        self._subs = [
            session.declare_subscriber(keys.motors_state, lambda s: self._add(self.states, s, MotorState)),
            session.declare_subscriber(keys.motors_events, lambda s: self._add(self.events, s, MotorEvent)),
        ]

    def _add(self, into: list, sample: zenoh.Sample, typ: type) -> None:
        msg = decode(sample.payload.to_bytes(), typ)
        with self.cv:
            into.append(msg)
            self.cv.notify_all()

    def state(self, pred: Callable[[MotorState], bool], timeout: float = 5.0, after: int = 0) -> MotorState:
        with self.cv:
            ok = self.cv.wait_for(lambda: any(pred(s) for s in self.states[after:]), timeout)
            assert ok, f"no such state within {timeout} s; last: {self.states[-1] if self.states else None}"
            return next(s for s in self.states[after:] if pred(s))

    def event(self, pred: Callable[[MotorEvent], bool], timeout: float = 5.0) -> MotorEvent:
        with self.cv:
            assert self.cv.wait_for(lambda: any(pred(e) for e in self.events), timeout), self.events
            return next(e for e in self.events if pred(e))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


@contextmanager
def client(session: zenoh.Session, keys: Keys, name: str, heartbeat: bool = True) -> Iterator[None]:
    """A commanding client: its liveliness token, and heartbeats every 20 ms (the contract) until the block ends."""
    token = session.liveliness().declare_token(keys.alive(name))
    stop = threading.Event()

    def beat() -> None:
        pub = session.declare_publisher(keys.safety_heartbeat)
        n = 0
        while not stop.wait(0.02):
            pub.put(encode(Heartbeat(stamp_ns=time.time_ns(), seq=n, client=name)))
            n += 1
        pub.undeclare()

    th = threading.Thread(target=beat, daemon=True)
    if heartbeat:
        th.start()
    try:
        yield
    finally:
        stop.set()
        if heartbeat:
            th.join()
        token.undeclare()


class Cmd:
    def __init__(self, session: zenoh.Session, keys: Keys, name: str) -> None:
        self.session, self.keys, self.name, self.n = session, keys, name, 0

    def __call__(self, typ: type, **kw: object) -> MotorReply:
        self.n += 1
        c: MotorCommand = typ(id=f"{self.name}-{self.n}", stamp_ns=time.time_ns(), seq=self.n, client=self.name, **kw)
        return request(self.session, self.keys.motors_cmd, c, MotorReply, timeout_s=5.0)

    def reject(self, typ: type, code: str, **kw: object) -> RequestError:
        with pytest.raises(RequestError) as ei:
            self(typ, **kw)
        assert ei.value.code == code, ei.value
        assert ei.value.rid == f"{self.name}-{self.n}"
        return ei.value


def still_since(w: Watch, k: int) -> None:
    """Every state from index k on: zero velocity and the same positions."""
    with w.cv:
        states = list(w.states[k:])
    assert states
    assert all(m.velocity_mm_s == 0.0 for s in states for m in s.motors)
    assert len({tuple(m.position_steps for m in s.motors) for s in states}) == 1


def check_estop(session: zenoh.Session, keys: Keys, w: Watch, cmd: Cmd, period_s: float) -> None:
    """E-stop during a move: no state stamped after its arrival shows motion; the very next cycle stopped."""
    rep = cmd(Move, target_mm=HOME, duration_s=2.0)
    w.state(lambda s: s.status is MotorStatus.MOVING and any(m.velocity_mm_s != 0 for m in s.motors),
            after=len(w.states))
    session.put(keys.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=0, source="test", reason="t")))
    hit = w.state(lambda s: s.status is MotorStatus.ESTOP)
    w.state(lambda s: True, after=len(w.states) + 5)
    with w.cv:
        states = list(w.states)
    rx = hit.estop_ns
    assert rx is not None
    after_rx = [s for s in states if s.stamp_ns >= rx]
    assert after_rx and all(s.status is MotorStatus.ESTOP for s in after_rx)
    assert all(m.velocity_mm_s == 0.0 for s in after_rx for m in s.motors)
    # The state one seq earlier was a moving one that started before the e-stop arrived: the stop came in
    # the first cycle after it, at most one period (plus scheduling slack) later.
    i = states.index(hit)
    assert states[i - 1].seq == hit.seq - 1 and states[i - 1].status is MotorStatus.MOVING
    assert states[i - 1].stamp_ns <= rx
    assert hit.stamp_ns - rx <= (period_s + 0.02) * 1e9
    ev = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
    assert ev.reason is DoneReason.ESTOP


def test_commands_rejections_motion_and_estop(start_service, session, keys, tmp_path):
    start_service("motors", motors_config(tmp_path))
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "tester")
    try:
        with client(session, keys, "tester"):
            first = w.state(lambda s: True)
            assert first.status is MotorStatus.DISABLED and not first.enabled and not first.homed
            k0 = len(w.states)
            cmd.reject(Move, "disabled", target_mm=HOME)
            cmd(Enable)
            cmd.reject(Move, "not_homed", target_mm=HOME)
            cmd(Home)
            w.event(lambda e: e.kind is EventKind.HOMED)
            bad = target([0.2, 0.0, 0.0, 0.0])
            bad[3] = 500.0
            e = cmd.reject(Move, "limit", target_mm=bad)
            assert "c4" in e.message and "soft limits" in e.message
            e = cmd.reject(Move, "too_fast", target_mm=target([0.0, 0.0, 0.0, 1.4]), duration_s=0.05)
            assert "too short" in e.message
            nobody = Cmd(session, keys, "nobody")
            nobody.reject(Move, "no_client", target_mm=HOME)
            # NaN and unknown commands never reach the service logic.
            head = b'"stamp_ns":1,"seq":0,"client":"tester"'
            for raw in (b'{"cmd":"move","id":"n1",' + head + b',"target_mm":[NaN,0,0,0,0,0,0,0]}',
                        b'{"cmd":"fly","id":"n2",' + head + b"}"):
                reps = list(session.get(keys.motors_cmd, payload=raw, timeout=5.0))
                assert len(reps) == 1 and reps[0].err is not None
                assert decode(reps[0].err.payload.to_bytes(), ErrorReply).error.code in ("malformed", "invalid_message")
            w.state(lambda s: s.status is MotorStatus.IDLE, after=len(w.states))
            still_since(w, k0)

            # A real move: all motors arrive together, at the applied (rounded) target.
            goal = target([0.3, -0.3, 0.2, 0.4])
            rep = cmd(Move, target_mm=goal, duration_s=0.6)
            assert rep.accepted and rep.status is MotorStatus.MOVING and rep.target_steps is not None
            assert rep.rounding_mm is not None and max(map(abs, rep.rounding_mm)) < 0.01
            cmd.reject(Move, "busy", target_mm=HOME)
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
            assert done.reason is DoneReason.COMPLETED and done.position_steps == rep.target_steps
            end = w.state(lambda s: s.status is MotorStatus.IDLE and s.seq > 0, after=len(w.states))
            assert [m.position_steps for m in end.motors] == rep.target_steps

            check_estop(session, keys, w, cmd, PERIOD_S)
            e = cmd.reject(Move, "estop", target_mm=HOME)
            assert 'test: "t"' in e.message and "safety/clear" in e.message
            cmd.reject(Enable, "estop")
            check_only_the_clear_key_clears(session, keys, w, cmd)
    finally:
        w.close()


def check_only_the_clear_key_clears(session: zenoh.Session, keys: Keys, w: Watch, cmd: Cmd) -> None:
    """Latched by an e-stop: clear_fault on the command key and bad clears change nothing; the operator's
    clear on safety/clear is answered after the cycle that applied it, with its measurement; nothing moves."""
    k1 = len(w.states)
    # An old client's clear_fault on motors/cmd: refused by the decoder, naming the field and the value.
    reps = list(session.get(keys.motors_cmd, payload=old_clear_fault("old-1", cmd.name), timeout=5.0))
    assert len(reps) == 1 and reps[0].err is not None
    err = decode(reps[0].err.payload.to_bytes(), ErrorReply)
    assert err.id == "old-1" and err.error.code == "invalid_message", err
    assert "clear_fault" in err.error.message and "$.cmd" in err.error.message, err
    assert_bad_clears_refused(session, keys)
    w.state(lambda s: True, after=len(w.states) + 3)
    with w.cv:
        assert all(s.status is MotorStatus.ESTOP for s in w.states[k1:])  # still latched
    cmd.reject(Move, "estop", target_mm=HOME)

    wait_released(w.states[k1].stamp_ns)  # one e-stop sample: released once RELEASE_S has passed without another
    rep = one_clear(session, keys, "clr-1", "motors", reason="drill over")
    assert rep.ok and rep.cleared and rep.status == "idle" and rep.latched_reason == 'e-stop by test: "t"', rep
    assert not rep.moving and rep.enabled and rep.position_mm is not None and len(rep.position_mm) == 8
    # The reply's measurement is that of a published state: the first unlatched one.
    st = w.state(lambda s: s.seq == rep.state_seq, after=k1)
    assert st.status is MotorStatus.IDLE and st.stamp_ns == rep.measured_ns
    assert rep.position_mm == st.cable_mm() and rep.velocity_mm_s == [0.0] * 8
    with w.cv:
        before = [s for s in w.states[k1:] if s.seq < st.seq]
    assert before and all(s.status is MotorStatus.ESTOP for s in before)
    ev = w.event(lambda e: e.kind is EventKind.CLEARED)
    assert ev.detail == "by operator: drill over"
    w.state(lambda s: True, after=len(w.states) + 3)
    still_since(w, k1)  # a clear never moves anything
    again = one_clear(session, keys, "clr-2", "motors")
    assert again.ok and not again.cleared and again.latched_reason is None and again.message == "nothing was latched"
    # Commands work again.
    rep2 = cmd(Move, target_mm=target([0.1, 0.0, 0.0, 0.0]), duration_s=0.3)
    done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep2.id)
    assert done.reason is DoneReason.COMPLETED


VICTIM = textwrap.dedent("""
    import sys, threading, time
    import zenoh
    from services.common.bus import request, zenoh_config
    from services.common.keys import Keys
    from services.common.messages import encode
    from services.interfaces.safety import Heartbeat
    from services.interfaces.motors import Move, MotorReply
    endpoint, goal = sys.argv[1], [float(v) for v in sys.argv[2].split(",")]
    keys = Keys("swab")
    s = zenoh.open(zenoh_config("configs/zenoh/client.json5", connect=[endpoint]))
    token = s.liveliness().declare_token(keys.alive("victim"))
    pub = s.declare_publisher(keys.safety_heartbeat)
    def beat():
        n = 0
        while True:
            pub.put(encode(Heartbeat(stamp_ns=time.time_ns(), seq=n, client="victim")))
            n += 1
            time.sleep(0.02)
    threading.Thread(target=beat, daemon=True).start()
    from services.common.bus import RequestError
    # Until the motors see this client's token they answer `no_client`: that reply is the wait.
    for attempt in range(100):
        try:
            rep = request(s, keys.motors_cmd, Move(id=f"v{attempt}", stamp_ns=time.time_ns(), seq=0,
                          client="victim", target_mm=goal, duration_s=5.0), MotorReply, timeout_s=5.0)
            break
        except RequestError as exc:
            if exc.code != "no_client":
                raise
    print("MOVING", rep.id, flush=True)
    time.sleep(60)  # stay alive (heartbeating) until the test kills this process
""")


def plan_points(goal_alpha: list[float], speed_rad_s: float, rate_hz: float = 50.0) -> list[Setpoint]:
    from services.robot_model.plan import plan_joint

    p = plan_joint(MODEL, [0.0] * 4, goal_alpha, max_speed=speed_rad_s, max_accel=1.5, rate_hz=rate_hz)
    return [Setpoint(t_s=float(t), cable_mm=[float(c) for c in cab], alpha_rad=[float(a) for a in al])
            for t, cab, al in zip(p.t_s, p.cable_mm, p.alpha, strict=True)]


def test_deadman_stops_a_trajectory_within_deadman_s_plus_one_cycle(start_service, session, keys):
    """Heartbeats stop mid-trajectory: on the motors' own stamps, last beat heard -> ramp started within
    deadman_s + one cycle, and the ramp -> done (every motor at rest) within the jerk-limited stop's time
    from the plan's cable speed (2 sqrt(v / max_jerk): 32 ms from 5 mm/s at 20000 mm/s^3) plus two cycles."""
    start_service("motors")
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "runner")
    beats = Heartbeats(session, keys, "runner")
    try:
        cmd(Enable)
        cmd(Home)
        w.event(lambda e: e.kind is EventKind.HOMED)
        pts = plan_points([0.0, 0.0, 0.6, 0.0], 0.25)  # 2.5 s; cables up to ~4 mm/s
        rep = cmd(Trajectory, points=pts)
        w.state(lambda s: s.active_cmd_id == rep.id and s.client_heard_ns is not None
                and any(abs(m.velocity_mm_s) > 2.0 for m in s.motors), after=len(w.states))
        beats.silence()
        done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
        assert done.reason is DoneReason.DEADMAN and "no heartbeat" in done.detail, done
        with w.cv:
            mine = [s for s in w.states if s.active_cmd_id == rep.id]
        heard = max(s.client_heard_ns or 0 for s in mine)
        ramp = next(s for s in mine if s.decelerating)
        rest = w.state(lambda s: s.status is MotorStatus.IDLE and s.stamp_ns >= done.stamp_ns)
        assert all(m.velocity_mm_s == 0.0 for m in rest.motors)
        assert all(s.stamp_ns > heard + 0.1e9 for s in mine if s.decelerating)  # not before deadman_s
        to_ramp, to_done = (ramp.stamp_ns - heard) * 1e-6, (done.stamp_ns - heard) * 1e-6
        print(f"\ndeadman: last heartbeat heard -> ramp {to_ramp:.1f} ms, -> done (at rest) {to_done:.1f} ms")
        assert to_ramp <= (0.1 + PERIOD_S + 0.02) * 1e3  # deadman_s + one cycle (+ scheduling slack)
        assert to_done - to_ramp <= (2 * math.sqrt(5.0 / 20_000.0) + 2 * PERIOD_S) * 1e3
    finally:
        beats.close()
        w.close()


def test_deadman_stops_motion_when_the_client_dies_or_goes_quiet(start_service, session, keys, endpoint):
    start_service("motors")
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "operator")
    goal = target([0.0, 0.0, 0.0, 1.2])
    try:
        with client(session, keys, "operator"):
            cmd(Enable)
            cmd(Home)
            w.event(lambda e: e.kind is EventKind.HOMED)
        # A client process sends a 5 s move, then is killed (SIGKILL: no goodbye, its token times out).
        proc = subprocess.Popen([sys.executable, "-c", VICTIM, endpoint, ",".join(map(str, goal))],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            assert proc.stdout is not None
            seen, line = "", proc.stdout.readline()
            while line and not line.startswith("MOVING"):  # its log lines first (e.g. the bus's insecure warning)
                seen, line = seen + line, proc.stdout.readline()
            assert line.startswith("MOVING"), seen + line + proc.stdout.read()
            move_id = line.split()[1]
            w.state(lambda s: s.status is MotorStatus.MOVING and s.active_client == "victim"
                    and abs(s.motors[6].cable_mm - HOME[6]) > 1.0)
        finally:
            proc.kill()
            proc.wait()
        killed = time.monotonic()
        done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == move_id, timeout=5.0)
        assert done.reason is DoneReason.DEADMAN and "victim" in done.detail
        # The heartbeats stop with the process: far sooner than the 1 s liveliness lease.
        assert time.monotonic() - killed < 1.0
        rest = w.state(lambda s: s.status is MotorStatus.IDLE, after=len(w.states))
        assert [m.cable_mm for m in rest.motors] != pytest.approx(goal, abs=0.1)  # cut short, not finished
        k = len(w.states)
        w.state(lambda s: True, after=k + 10)
        still_since(w, k)

        # A client that stays alive but never sends heartbeats: its command was its last sign of life.
        quiet = Cmd(session, keys, "quiet")
        with client(session, keys, "quiet", heartbeat=False):
            rep = quiet(Move, target_mm=goal, duration_s=5.0)
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id, timeout=5.0)
            assert done.reason is DoneReason.DEADMAN and "heartbeat" in done.detail
            assert rep.measured_ns is not None and done.stamp_ns - rep.measured_ns < 0.5e9
    finally:
        w.close()


def test_500_hz_control_rate(start_service, session, keys, tmp_path):
    start_service("motors", motors_config(tmp_path, rate_hz=500.0))
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "fast")
    try:
        with client(session, keys, "fast"):
            cmd(Enable)
            cmd(Home)
            homed = w.event(lambda e: e.kind is EventKind.HOMED)
            # Past the start-up transient (states at rest are a 10 Hz keepalive: wait by stamp, not by seq).
            w.state(lambda s: s.stamp_ns > homed.stamp_ns + 0.4e9)
            k = len(w.states)
            rep = cmd(Move, target_mm=target([0.2, 0.2, -0.2, 0.3]), duration_s=0.5, profile=Profile.SCURVE)
            w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
            with w.cv:
                window = list(w.states[k:])
            dt = np.diff([s.stamp_ns for s in window]) * 1e-9
            assert window[0].rate_hz == 500.0
            # Loose (a shared 2-core CI machine); bench/motors.py measures the real rate and jitter.
            assert len(window) / (window[-1].stamp_ns - window[0].stamp_ns) * 1e9 > 400
            assert np.median(dt) == pytest.approx(0.002, abs=2e-4)
            assert [m.position_steps for m in window[-1].motors] == rep.target_steps
            check_estop(session, keys, w, cmd, 0.002)
    finally:
        w.close()
