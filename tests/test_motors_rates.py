"""motors/state at rest: a 10 Hz keepalive; every state while moving; the first at-rest state at once (issue 14)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from services.common.cadence import StateCadence, WakingTimer
from services.common.messages import encode
from services.interfaces.motors import DoneReason, Enable, EventKind, Home, MotorState, MotorStatus, Move
from services.interfaces.safety import EStop

from .test_motors_service import PERIOD_S, Cmd, Watch, client, motors_config, target

IDLE_HZ = 10.0  # configs/motors.toml [motors].idle_state_hz (the default)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_cadence_publishes_every_active_state_a_tail_then_the_keepalive():
    clk = Clock()
    c = StateCadence(IDLE_HZ, 0.01, 0.1, monotonic=clk)
    out = []
    for i in range(100):  # 1 s of 100 Hz cycles: moving for 0.2 s, then still
        clk.t = i * 0.01
        out.append(c.due(i < 20, "moving" if i < 20 else "rest"))
    assert all(out[:30])  # moving, then the tail of 0.1 s after the last active cycle
    rest = [i for i in range(30, 100) if out[i]]
    assert len(rest) == 7 and np.diff(rest).tolist() == [10] * 6, rest  # 10 Hz
    assert c.resting
    clk.t = 1.0
    assert c.due(False, "changed")  # a change at rest goes out at once
    clk.t = 1.01
    assert c.due(False, "changed") and not c.resting  # and the tail after it


def test_waking_timer_wakes_at_once_from_rest_and_stops():
    stop, wake = threading.Event(), threading.Event()
    t = WakingTimer(1000.0, 1 / 60.0, stop, wake)  # a rest period of 60 s: only the wake can end a wait
    wake.set()
    assert t.wait(idle=True) and not wake.is_set() and t.woken == 1
    threading.Timer(0.05, wake.set).start()  # a command arriving on another thread while the loop rests
    assert t.wait(idle=True) and t.woken == 2
    stop.set()
    wake.set()
    assert not t.wait(idle=True) and not t.wait(idle=False)


def rate_over(w: Watch, t0_ns: int, window_s: float) -> list[MotorState]:
    """The states stamped in [t0, t0 + window) by the service's own clock: waits for one stamped after it."""
    end = t0_ns + int(window_s * 1e9)
    w.state(lambda s: s.stamp_ns >= end, timeout=window_s + 10.0)
    with w.cv:
        return [s for s in w.states if t0_ns <= s.stamp_ns < end]


@pytest.mark.integration
def test_rest_keepalive_full_rate_moving_and_the_first_rest_state_at_once(start_service, session, keys, tmp_path):
    start_service("motors", motors_config(tmp_path))
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "rates")
    try:
        with client(session, keys, "rates"):
            cmd(Enable)
            cmd(Home)
            homed = w.event(lambda e: e.kind is EventKind.HOMED)
            # At rest: the keepalive rate (about 10 states a second instead of 100), and no seq gap.
            rest = rate_over(w, homed.stamp_ns + int(0.3e9), 2.0)
            print(f"\nat rest: {len(rest)} states in 2 s (idle_state_hz {IDLE_HZ:g}, control {1 / PERIOD_S:g} Hz)")
            assert 0.5 * 2 * IDLE_HZ <= len(rest) <= 1.5 * 2 * IDLE_HZ
            assert all(s.status is MotorStatus.IDLE and s.homed for s in rest)
            assert np.diff([s.seq for s in rest]).tolist() == [1] * (len(rest) - 1)

            # A command at rest is answered from a published state: its own cycle's.
            k = len(w.states)
            rep = cmd(Move, target_mm=target([0.2, -0.2, 0.1, 0.3]), duration_s=0.8)
            first = w.state(lambda s: s.seq == rep.state_seq, after=k)
            assert first.stamp_ns == rep.measured_ns and first.status is MotorStatus.MOVING
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
            assert done.reason is DoneReason.COMPLETED
            # The first state stamped after `done` (what the task runner's arm_at_rest waits for) is at rest
            # and comes one control cycle after it, not a keepalive period later.
            after = w.state(lambda s: s.stamp_ns >= done.stamp_ns, after=k)
            print(f"done -> first at-rest state after it: {(after.stamp_ns - done.stamp_ns) * 1e-6:.1f} ms")
            assert after.status is MotorStatus.IDLE and all(m.velocity_mm_s == 0.0 for m in after.motors)
            assert after.stamp_ns - done.stamp_ns <= (PERIOD_S + 0.03) * 1e9
            # Moving: every control cycle's state, from the command's cycle to the first at-rest one.
            with w.cv:
                moving = [s for s in w.states[k:] if s.seq <= after.seq and s.seq >= first.seq]
            assert [s.seq for s in moving] == list(range(first.seq, after.seq + 1))
            span = (moving[-1].stamp_ns - moving[0].stamp_ns) * 1e-9
            assert len(moving) / span >= 0.5 / PERIOD_S, (len(moving), span)  # loose: seq proves every cycle
            assert np.median(np.diff([s.stamp_ns for s in moving])) == pytest.approx(PERIOD_S * 1e9, rel=0.2)
            # ... then the keepalive again.
            again = rate_over(w, after.stamp_ns + int(0.3e9), 1.0)
            assert len(again) <= 1.5 * IDLE_HZ and all(s.status is MotorStatus.IDLE for s in again)

            # An e-stop at rest is published in the cycle that latched it (the loop runs at the control rate).
            sent = time.time_ns()
            session.put(keys.safety_estop, encode(EStop(stamp_ns=sent, seq=0, source="test", reason="rest")))
            hit = w.state(lambda s: s.status is MotorStatus.ESTOP)
            assert hit.estop_ns is not None and hit.stamp_ns - hit.estop_ns <= (PERIOD_S + 0.02) * 1e9
            with w.cv:
                prev = next(s for s in w.states if s.seq == hit.seq - 1)
            assert prev.status is MotorStatus.IDLE and prev.stamp_ns <= hit.estop_ns
    finally:
        w.close()


@pytest.mark.integration
def test_kinematics_follows_every_published_state_at_rest_and_moving(start_service, session, keys, tmp_path):
    """One kinematics/state per motor state (same stamp, source_seq = its seq), with the keepalive at rest
    and at the full rate while moving: the consumers see every state the motors publish."""
    from services.common.messages import decode
    from services.interfaces.kinematics import KinematicsState

    start_service("motors", motors_config(tmp_path))
    start_service("kinematics")
    w = Watch(session, keys)
    kin: list[KinematicsState] = []
    cv = threading.Condition()

    def on_kin(sample: zenoh.Sample) -> None:
        with cv:
            kin.append(decode(sample.payload.to_bytes(), KinematicsState))
            cv.notify_all()

    sub = session.declare_subscriber(keys.kinematics_state, on_kin)
    cmd = Cmd(session, keys, "kin")
    try:
        with client(session, keys, "kin"):
            cmd(Enable)
            cmd(Home)
            homed = w.event(lambda e: e.kind is EventKind.HOMED)
            rest = rate_over(w, homed.stamp_ns + int(0.3e9), 1.0)
            rep = cmd(Move, target_mm=target([0.1, 0.0, -0.1, 0.0]), duration_s=0.4)
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
            moved = rate_over(w, rep.measured_ns or 0, (done.stamp_ns - (rep.measured_ns or 0)) * 1e-9 + 0.05)
            last = moved[-1]
        with cv:  # kinematics follows a cycle or two behind
            assert cv.wait_for(lambda: any(k.source_seq >= last.seq for k in kin), 10.0)
            mine = {s.seq: s.stamp_ns for s in rest + moved}
            got = {k.source_seq: k.stamp_ns for k in kin if k.source_seq in mine}
        assert got == mine, sorted(set(mine) - set(got))[:5]
        assert len(rest) <= 1.5 * IDLE_HZ and len(moved) >= 0.8 * 0.4 / PERIOD_S
    finally:
        sub.undeclare()
        w.close()
