"""The motors state machine on the sim backend, cycle by cycle: rejections, faults, stops (no bus)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from services.common.bus import RequestFailed
from services.common.clock import SimClock
from services.common.deadman import Deadman
from services.interfaces.kinematics import Setpoint
from services.interfaces.motors import (
    DoneReason,
    Enable,
    EventKind,
    Hold,
    Home,
    MotorCommand,
    MotorStatus,
    Move,
    Profile,
    Stop,
    Trajectory,
)
from services.motors import report
from services.motors.backends.sim import SimBackend
from services.motors.config import FaultSpec, SimBackendConfig, axes, load_config
from services.motors.controller import Controller
from services.robot_model import model as kin
from services.robot_model.robot import load_model

from .conftest import ROOT

CFG = load_config(str(ROOT / "configs/motors.toml"))
MODEL = load_model(ROOT / "configs/robot.toml")
HOME = [m.home_mm for m in CFG.motors.motors]
B = {"stamp_ns": 1, "seq": 0, "client": "t"}


class Rig:
    def __init__(self, sim: SimBackendConfig | None = None, rate_hz: float = 100.0) -> None:
        params = CFG.motors
        params.rate_hz = rate_hz
        self.axes = axes(params)
        self.sim = SimBackend(sim or SimBackendConfig(), self.axes)
        self.sim.connect()
        self.ctl = Controller(params, self.axes, self.sim, SimClock(1))
        self.states: list = []
        self.n = 0

    def cmd(self, c: MotorCommand):
        return self.ctl.apply(self.ctl.prepare(c))

    def run(self, cycles: int) -> None:
        for _ in range(cycles):
            self.states.append(self.ctl.cycle(self.n, self.n))
            self.n += 1

    def until(self, pred, limit: int = 2000) -> None:
        for _ in range(limit):
            self.run(1)
            if pred(self.states[-1]):
                return
        raise AssertionError(f"condition not reached in {limit} cycles: {self.states[-1]}")

    def ready(self) -> Rig:
        self.cmd(Enable(id="e", **B))
        self.cmd(Home(id="h", **B))
        self.until(lambda s: s.status is MotorStatus.IDLE and s.homed)
        return self

    def positions(self) -> list[int]:
        return [m.position_steps for m in self.states[-1].motors]

    def events(self, kind: EventKind) -> list:
        return [e for e in self.ctl.events if e.kind is kind]


def _target(alpha: list[float]) -> list[float]:
    return [float(v) for v in kin.cable_lengths(MODEL, alpha)]


def test_move_arrives_together_and_reports_rounding():
    r = Rig().ready()
    tgt = _target([0.2, -0.1, 0.3, 0.0])
    rep = r.cmd(Move(id="m1", target_mm=tgt, duration_s=0.5, profile=Profile.SCURVE, **B))
    assert rep.duration_s == pytest.approx(0.5) and rep.target_steps is not None and rep.rounding_mm is not None
    assert max(abs(x) for x in rep.rounding_mm) <= 0.5 * r.axes[0].mm_per_step + 1e-12
    np.testing.assert_allclose(np.array(rep.target_mm) + rep.rounding_mm, tgt, atol=1e-9)
    r.until(lambda s: s.status is MotorStatus.IDLE)
    assert r.positions() == rep.target_steps
    done = r.events(EventKind.DONE)[-1]
    assert done.cmd_id == "m1" and done.reason is DoneReason.COMPLETED
    # Took the planned time, give or take one cycle; every motor was moving until near the end.
    moving = [s for s in r.states if s.status is MotorStatus.MOVING]
    assert abs(len(moving) * 0.01 - 0.5) <= 0.021
    assert r.sim.clamped == 0


@pytest.mark.parametrize("case", ["limit", "too_fast", "disabled", "not_homed", "busy", "fault", "estop", "jump"])
def test_rejected_commands_leave_every_motor_still(case):
    """A rejected command changes nothing: a twin rig that never got it sees exactly the same motion."""
    tgt = _target([0.1, 0.1, 0.1, 0.1])
    rigs = [Rig(), Rig()]
    for r in rigs:
        if case not in ("disabled", "not_homed"):
            r.ready()
        if case == "not_homed":
            r.cmd(Enable(id="e", **B))
        if case == "busy":
            r.cmd(Move(id="first", target_mm=tgt, duration_s=2.0, **B))
        if case == "fault":
            r.ctl.set_fault("test fault")
        if case == "estop":
            r.ctl.estop(1, "test")
        r.run(3)
    code = case
    if case == "limit":
        bad = list(tgt)
        bad[4] = CFG.motors.motors[4].max_mm + 0.5
        c: MotorCommand = Move(id="x", target_mm=bad, **B)
    elif case == "jump":
        pts = [Setpoint(t_s=0.0, cable_mm=tgt, alpha_rad=[0.1] * 4)]
        c, code = Trajectory(id="x", points=pts, **B), "too_fast"
    else:
        c = Move(id="x", target_mm=HOME if case == "busy" else tgt,
                 duration_s=0.01 if case == "too_fast" else None, **B)
    with pytest.raises(RequestFailed) as ei:
        rigs[0].cmd(c)
    assert ei.value.code == code, ei.value
    for r in rigs:
        r.run(30)
    a, b = ([[m.position_steps for m in s.motors] for s in r.states] for r in rigs)
    assert a == b
    if case != "busy":
        assert len({tuple(p) for p in a}) == 1
        assert all(m.velocity_mm_s == 0.0 for s in rigs[0].states for m in s.motors)


@pytest.mark.parametrize("kind", ["stall", "step_loss", "driver_fault"])
def test_injected_faults_end_in_fault_with_nothing_moving(kind):
    r = Rig(SimBackendConfig(faults=[FaultSpec(kind=kind, motor=2, after_s=0.1, steps=80)])).ready()
    r.cmd(Move(id="m", target_mm=_target([0.0, 0.6, 0.0, 0.0]), **B))
    r.until(lambda s: s.status is MotorStatus.FAULT, 200)
    st = r.states[-1]
    assert st.fault and ("following error on m3" in st.fault or "driver fault on m3" in st.fault)
    assert [e.reason for e in r.events(EventKind.DONE)] == [DoneReason.FAULT]
    r.run(10)
    assert all(m.velocity_mm_s == 0.0 for s in r.states[-10:] for m in s.motors)
    assert len({tuple(m.position_steps for m in s.motors) for s in r.states[-10:]}) == 1
    with pytest.raises(RequestFailed):
        r.cmd(Move(id="again", target_mm=HOME, **B))
    r.ctl.clear_latch("by t")  # the operator's clear (safety/clear)
    r.run(5)
    assert r.states[-1].status is MotorStatus.IDLE and r.states[-1].fault is None
    assert all(m.velocity_mm_s == 0.0 for m in r.states[-1].motors)  # clearing never moves anything


def test_stop_decelerates_within_limits_and_estop_stops_at_once():
    r = Rig().ready()
    r.cmd(Move(id="m", target_mm=_target([0.0, 0.0, 0.0, 1.2]), **B))
    r.run(15)
    r.cmd(Stop(id="s", **B))
    r.until(lambda s: s.status is MotorStatus.IDLE)
    sp = np.array([[m.setpoint_steps for m in s.motors] for s in r.states[-30:]
                   if s.motors[0].setpoint_steps is not None], dtype=float)
    acc = np.abs(np.diff(sp, 2, axis=0)) / 0.01**2
    amax = np.array([a.amax for a in r.axes])
    assert (acc <= amax * 1.05 + 2 / 0.01**2).all()  # two steps of rounding
    assert r.events(EventKind.DONE)[-1].reason is DoneReason.STOPPED
    # E-stop: the very next state is still, and it latches.
    r.cmd(Move(id="m2", target_mm=HOME, **B))
    r.run(10)
    assert any(m.velocity_mm_s != 0 for m in r.states[-1].motors)
    r.ctl.estop(123, "test")
    r.run(1)
    st = r.states[-1]
    assert st.status is MotorStatus.ESTOP and st.estop_ns == 123
    assert all(m.velocity_mm_s == 0.0 for m in st.motors)
    r.run(5)
    assert r.states[-1].status is MotorStatus.ESTOP and r.positions() == [m.position_steps for m in st.motors]
    # Hold: cleared, moving again, then frozen in the next cycle (not latched).
    r.ctl.clear_latch()
    r.cmd(Move(id="m3", target_mm=_target([0.0, 0.0, 0.0, 1.2]), **B))
    r.run(10)
    r.cmd(Hold(id="h", **B))
    r.run(1)
    assert r.states[-1].status is MotorStatus.IDLE
    assert all(m.velocity_mm_s == 0.0 for m in r.states[-1].motors)
    assert r.events(EventKind.DONE)[-1].reason is DoneReason.HELD


def test_trajectory_follows_setpoints_from_where_the_motors_are():
    r = Rig().ready()
    a = np.linspace(0, 1, 51)[:, None] * np.array([0.3, -0.2, 0.25, 0.1])[None, :]
    pts = [Setpoint(t_s=0.04 * k, cable_mm=_target(list(al)), alpha_rad=list(al)) for k, al in enumerate(a)]
    rep = r.cmd(Trajectory(id="tr", points=pts, **B))
    assert rep.duration_s == pytest.approx(2.0)
    r.until(lambda s: s.status is MotorStatus.IDLE)
    np.testing.assert_allclose([m.cable_mm for m in r.states[-1].motors], pts[-1].cable_mm,
                               atol=r.axes[0].mm_per_step)
    mid = r.states[-101]  # 1 s before the end, half way along
    np.testing.assert_allclose([m.cable_mm for m in mid.motors], _target(list(a[25])), atol=0.1)
    # A trajectory faster than a motor can follow is refused whole.
    fast = [Setpoint(t_s=0.001 * k, cable_mm=p.cable_mm, alpha_rad=p.alpha_rad) for k, p in enumerate(reversed(pts))]
    fast[0] = Setpoint(t_s=0.0, cable_mm=pts[-1].cable_mm, alpha_rad=pts[-1].alpha_rad)
    with pytest.raises(RequestFailed, match="would move at"):
        r.cmd(Trajectory(id="fast", points=fast, **B))


class FakeTime:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_deadman_stops_the_commanding_clients_motion_with_a_controlled_ramp():
    now = FakeTime()
    dm = Deadman(0.1, monotonic=now)
    dm.token("t", True)
    r = Rig().ready()
    r.cmd(Move(id="m", target_mm=_target([0.5, 0.5, 0.0, 0.0]), **B))
    r.run(10)
    for _ in range(9):  # beats every 20 ms: never stopped
        now.t += 0.02
        dm.beat("t")
        r.ctl.deadman(dm, 10**9)
        r.run(1)
    st = r.states[-1]
    assert st.status is MotorStatus.MOVING and not st.decelerating and st.client_heard_ns == 10**9
    now.t += 0.099
    r.ctl.deadman(dm, 10**9)
    assert not r.ctl.decelerating
    now.t += 0.002  # 101 ms of silence
    r.ctl.deadman(dm, 10**9)
    r.run(1)
    st = r.states[-1]
    assert st.decelerating and st.status is MotorStatus.MOVING
    assert st.client_heard_ns == 10**9 - round(0.101e9)
    r.until(lambda s: s.status is MotorStatus.IDLE, 100)
    done = r.events(EventKind.DONE)[-1]
    assert done.reason is DoneReason.DEADMAN and "no heartbeat for 0.101 s" in done.detail
    # The ramp respected the acceleration limit (a category 1 stop, not a jump to zero).
    sp = np.array([[m.setpoint_steps for m in s.motors] for s in r.states[-40:]
                   if s.motors[0].setpoint_steps is not None], dtype=float)
    acc = np.abs(np.diff(sp, 2, axis=0)) / 0.01**2
    assert len(sp) > 10 and (acc <= np.array([a.amax for a in r.axes]) * 1.05 + 2 / 0.01**2).all()
    # A token that disappears stops the next motion too.
    r.cmd(Move(id="m2", target_mm=HOME, **B))
    r.run(5)
    dm.beat("t")
    dm.token("t", False)
    r.ctl.deadman(dm, 0)
    r.until(lambda s: s.status is MotorStatus.IDLE, 100)
    done = r.events(EventKind.DONE)[-1]
    assert done.cmd_id == "m2" and done.reason is DoneReason.DEADMAN and "liveliness" in done.detail


def test_a_kinematics_joint_plan_is_accepted_as_a_trajectory():
    from services.robot_model.plan import plan_joint

    r = Rig().ready()
    goal = [0.4, -0.3, 0.5, 0.6]
    p = plan_joint(MODEL, [0.0] * 4, goal, max_speed=0.5, max_accel=1.0, rate_hz=50.0)
    pts = [Setpoint(t_s=float(t), cable_mm=[float(c) for c in cab], alpha_rad=[float(a) for a in al])
           for t, cab, al in zip(p.t_s, p.cable_mm, p.alpha, strict=True)]
    rep = r.cmd(Trajectory(id="plan", points=pts, **B))
    assert rep.duration_s == pytest.approx(float(p.t_s[-1]))
    r.until(lambda s: s.status is MotorStatus.IDLE, 5000)
    got = kin.cable_fk(MODEL, [m.cable_mm for m in r.states[-1].motors], tol_mm=0.5).alpha
    np.testing.assert_allclose(got, goal, atol=2e-3)
    assert r.events(EventKind.DONE)[-1].reason is DoneReason.COMPLETED


def test_homing_finds_the_switches_and_never_moves_before_it_is_asked():
    offsets = [200, -150, 0, 40, -40, 0, 300, -300]
    r = Rig(SimBackendConfig(start_offset_steps=offsets, homing_speed_mm_s=20.0))
    r.cmd(Enable(id="e", **B))
    r.run(20)
    assert r.positions() == [0] * 8 and not r.states[-1].homed  # power-on counter, nothing moved
    r.cmd(Home(id="h", **B))
    r.run(1)
    assert r.states[-1].status is MotorStatus.HOMING
    with pytest.raises(RequestFailed) as ei:
        r.cmd(Move(id="x", target_mm=HOME, **B))
    assert ei.value.code == "busy"
    # A deadman trip aborts homing where it is (never "finish it anyway"); homing again completes it.
    r.run(5)
    r.ctl.deadman(Deadman(0.1), 0)  # the client has no token
    r.run(1)
    assert r.states[-1].status is MotorStatus.IDLE and not r.states[-1].homed
    assert r.events(EventKind.DONE)[-1].reason is DoneReason.DEADMAN
    r.run(5)
    assert all(m.velocity_mm_s == 0.0 for m in r.states[-1].motors)
    r.cmd(Home(id="h", **B))
    r.until(lambda s: s.status is MotorStatus.IDLE, 500)
    assert r.states[-1].homed and r.positions() == [0] * 8
    assert r.sim.offset == [0] * 8
    assert [e.cmd_id for e in r.events(EventKind.HOMED)] == ["h"]


# Mostly inside the soft limits (so the planner really runs), sometimes anywhere the type allows.
_inside = st.tuples(*(st.floats(m.min_mm, m.max_mm) for m in CFG.motors.motors)).map(list)
_anywhere = st.lists(st.floats(-10_000.0, 10_000.0), min_size=8, max_size=8)


@settings(max_examples=300, deadline=None)
@given(_inside | _anywhere, st.none() | st.floats(0.001, 3600.0), st.none() | st.floats(0.01, 1000.0),
       st.booleans())
def test_any_move_the_type_admits_is_planned_or_refused_never_an_arithmetic_error(mm, duration, speed, scurve):
    """Every value the message bounds allow ends in a checked motion or a RequestFailed (never latching)."""
    r = PLAN_RIG
    c = Move(id="f", target_mm=[float(v) for v in mm], duration_s=duration,
             speed_mm_s=None if duration is not None else speed,
             profile=Profile.SCURVE if scurve else Profile.TRAPEZOID, **B)
    _prepared_or_refused(r, c)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 3600.0), st.floats(-0.05, 0.05)), min_size=1, max_size=30))
def test_any_trajectory_the_type_admits_is_planned_or_refused(pts):
    base = np.array(HOME)
    sps = [Setpoint(t_s=t, cable_mm=[float(v) for v in base + d], alpha_rad=[0.0] * 4) for t, d in pts]
    _prepared_or_refused(PLAN_RIG, Trajectory(id="t", points=sps, **B))


def _prepared_or_refused(r: Rig, c: MotorCommand) -> None:
    try:
        prep = r.ctl.prepare(c)
    except RequestFailed as exc:
        assert exc.code in ("limit", "too_fast", "bad_request"), exc
        event(f"refused {exc.code}")
        return
    event("planned")
    m = prep.motion
    assert m is not None and 0.0 <= m.duration <= 3600.0
    for t in np.linspace(0.0, m.duration, 7):
        assert np.isfinite(np.asarray(m.sample(float(t)), dtype=float)).all()


PLAN_RIG = Rig().ready()


@pytest.mark.parametrize("after_cycles", [3, 40])
def test_a_stop_mid_trajectory_keeps_the_direction_never_reverses_and_is_within_the_limits(after_cycles):
    """The Ruckig stop ramp from a kinematics plan while it accelerates (3 cycles in) or cruises: every motor
    keeps moving the way it went until rest (no reversal), within its acceleration limit, and the ramp lasts
    what the stop's reply said."""
    from services.robot_model.plan import plan_joint

    r = Rig().ready()
    p = plan_joint(MODEL, [0.0] * 4, [0.4, -0.3, 0.5, 0.6], max_speed=0.5, max_accel=1.0, rate_hz=50.0)
    pts = [Setpoint(t_s=float(t), cable_mm=[float(c) for c in cab], alpha_rad=[float(a) for a in al])
           for t, cab, al in zip(p.t_s, p.cable_mm, p.alpha, strict=True)]
    r.cmd(Trajectory(id="plan", points=pts, **B))
    r.run(after_cycles)
    before = np.array([[m.setpoint_steps for m in s.motors] for s in r.states[-2:]], dtype=float)
    rep = r.cmd(Stop(id="s", **B))
    assert rep.duration_s is not None and rep.duration_s > 0
    n0 = len(r.states)
    r.until(lambda s: s.status is MotorStatus.IDLE)
    ramp = np.array([[m.setpoint_steps for m in s.motors] for s in r.states[n0 - 1:]], dtype=float)
    assert abs((len(r.states) - n0) * 0.01 - rep.duration_s) <= 0.021  # the cycles it took, within two
    direction = np.sign(before[-1] - before[0])
    steps = np.diff(ramp, axis=0) * direction
    assert (steps >= -1.0).all(), "a motor reversed during the stop"  # one step of rounding
    acc = np.abs(np.diff(np.vstack([before, ramp[1:]]), 2, axis=0)) / 0.01**2
    amax = np.array([a.amax for a in r.axes])
    assert (acc <= amax * 1.05 + 2 / 0.01**2).all()  # two steps of rounding
    assert r.events(EventKind.DONE)[-1].reason is DoneReason.STOPPED


def test_raw_cadence_inputs_match_the_states_they_stand_for():
    """The service decides a state's cadence on the controller's raw values (report.raw_in_motion, raw_key)
    without building the state: over homing, moves, a stop, a deadman stop, an e-stop and its clear, they
    say what in_motion and rest_key of the built state say (a rest key change is always a raw key change,
    an unchanged raw key always an unchanged rest key)."""
    r = Rig()
    seen: list[tuple[bool, tuple, bool, tuple]] = []

    def cycles(n: int) -> None:
        for _ in range(n):
            st = r.ctl.cycle(r.n, r.n)
            r.n += 1
            seen.append((report.raw_in_motion(r.ctl), report.raw_key(r.ctl), report.in_motion(st),
                         report.rest_key(st)))

    r.cmd(Enable(id="e", **B))
    r.cmd(Home(id="h", **B))
    cycles(300)
    r.cmd(Move(id="m", target_mm=_target([0.0, 0.0, 0.0, 1.2]), **B))
    cycles(20)
    r.cmd(Stop(id="s", **B))
    cycles(60)
    dm = Deadman(0.05)
    dm.token("t", True)
    dm.beat("t")
    r.cmd(Move(id="m2", target_mm=HOME, **B))
    cycles(10)
    r.ctl.deadman(dm, r.n)  # silent client: a deadman stop
    cycles(10)
    for _ in range(20):
        r.ctl.deadman(dm, r.n)
        cycles(1)
    r.ctl.estop(123, "test")
    cycles(5)
    r.ctl.clear_latch()
    cycles(5)
    assert any(s[0] for s in seen) and not all(s[0] for s in seen)
    for (raw_m, raw_k, m, k), (_, prev_raw, _, prev_k) in zip(seen[1:], seen[:-1], strict=True):
        assert raw_m == m
        if k != prev_k:
            assert raw_k != prev_raw
        if raw_k == prev_raw:
            assert k == prev_k
    # The raw key changes on its own only where a re-sync forgets the previous setpoint (homed, e-stop, clear:
    # the following error reads 0 either way): one extra state published, never a missing one.
    changes = sum(a[1] != b[1] for a, b in zip(seen[1:], seen[:-1], strict=True))
    rest_changes = sum(a[3] != b[3] for a, b in zip(seen[1:], seen[:-1], strict=True))
    assert rest_changes <= changes <= rest_changes + 3
