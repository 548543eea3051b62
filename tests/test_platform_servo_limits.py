"""The platform's servo in-process, on a fake clock: each cycle's limits, the setpoint deadman, the controller."""

from __future__ import annotations

import math

import pytest

from services.common.bus import RequestFailed
from services.common.clock import WallClock
from services.common.messages import encode
from services.interfaces.platform import BaseCmd, BaseRequest, BaseServo, BaseStatus, DoneReason
from services.platform.backends import Refused, Servo, StageCommand, Stop
from services.platform.config import PlatformParams
from services.platform.controller import Controller
from services.platform.servo import FINAL_MM, ServoRun, SetpointSorter

from .test_platform_controller import FakeStage

P = PlatformParams()
CYCLE = 1.0 / P.rate_hz
HORIZON_S = 0.05 + 0.06  # the sim stage's servo_extrapolate_s + servo_lookahead_s (configs/sim.toml defaults)


def run(speed: float = 20.0, travel: float = 5.0, start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ServoRun:
    return ServoRun("s1", "task", start, speed, travel, P.servo_timeout_s, CYCLE, P.servo_wall_s, 0.0)


def sp(seq: int, target: list[float], vel: list[float] | None = None, cmd_id: str = "s1",
       client: str = "task") -> BaseServo:
    return BaseServo(stamp_ns=1, seq=seq, cmd_id=cmd_id, client=client, target_mm=target,
                     velocity_mm_s=vel or [0.0, 0.0, 0.0])


def test_newest_setpoint_of_this_run_wins_and_the_others_are_dropped_by_name():
    r = run()
    assert r.offer(0.01, sp(1, [0.0, 0.0, 1.0])) is None
    assert "client" in (r.offer(0.02, sp(2, [0.0, 0.0, 2.0], client="intruder")) or "")
    assert "cmd_id" in (r.offer(0.02, sp(2, [0.0, 0.0, 2.0], cmd_id="s0")) or "")
    assert "not newer" in (r.offer(0.03, sp(1, [0.0, 0.0, 3.0])) or "")  # a late duplicate
    assert r.offer(0.04, sp(5, [0.0, 0.0, 4.0])) is None
    assert r.setpoint is not None and r.setpoint.seq == 5 and r.used == 2
    sorter = SetpointSorter()
    sorter.sort([(0.05, b"{nope"), (0.05, b"x" * 2000), (0.06, encode(sp(6, [0.0, 0.0, 1.0], cmd_id="s9")))], r)
    sorter.sort([(0.07, encode(sp(7, [0.0, 0.0, 1.0])))], None)  # no servo running
    assert sorter.dropped == 4 and r.dropped == {"undecodable:": 1, "oversize": 1, "cmd_id": 1}
    assert r.setpoint.seq == 5


def test_each_cycle_extrapolates_at_most_two_cycles_and_holds_the_speed_cap():
    r = run(speed=100.0, travel=20.0, start=(0.0, 1.0, 0.0))
    r.offer(0.0, sp(1, [0.0, 1.0, 0.0], [0.0, 10.0, 0.0]))
    r.last_cycle = 0.0
    assert r.command(0.01).target_mm == pytest.approx((0.0, 1.1, 0.0))  # 10 ms after it came: moved on
    assert r.command(0.2).target_mm == pytest.approx((0.0, 1.0 + 10.0 * 2 * CYCLE, 0.0))  # not 0.2 s ahead
    assert not r.limited
    # A far setpoint: the applied target moves at the cap along the way, and that is its velocity.
    r = run(speed=20.0, travel=20.0)
    r.offer(0.0, sp(1, [3.0, 0.0, 4.0]))
    r.last_cycle = 0.0
    c = r.command(CYCLE)
    assert math.hypot(*c.target_mm) == pytest.approx(20.0 * CYCLE)
    assert c.velocity_mm_s == pytest.approx((12.0, 0.0, 16.0)) and r.limited
    # A feed-forward above the cap is scaled to it.
    r = run(speed=20.0, travel=20.0)
    r.offer(0.0, sp(1, [0.0, 0.0, 0.0], [30.0, 0.0, 40.0]))
    r.last_cycle = 0.0
    assert math.hypot(*r.command(0.0).velocity_mm_s) == pytest.approx(20.0) and r.limited


def test_a_box_wall_is_approached_so_that_the_stages_extrapolation_never_passes_it():
    for speed in (5.0, 20.0, 50.0):
        r = run(speed=speed, travel=2.0, start=(0.0, 0.0, 4.0))
        r.offer(0.0, sp(1, [3.0, 0.0, 13.0], [speed, 0.0, 0.0]))
        t, reached = 0.0, None
        for k in range(200):
            t += CYCLE
            r.last_cycle = t - CYCLE
            c = r.command(t)
            for x, v, wall in zip(c.target_mm, c.velocity_mm_s, (2.0, 2.0, 6.0), strict=True):
                assert x <= wall + 1e-12 and x + max(v, 0.0) * HORIZON_S <= wall + 1e-12, (speed, k, c)
            assert math.hypot(*c.velocity_mm_s) <= speed + 1e-9
            if reached is None and c.target_mm == pytest.approx((2.0, 0.0, 6.0), abs=1e-12):
                reached = t
        assert reached is not None and r.limited, speed
        # Slowed near the wall, but not by much: an exponential approach with the last FINAL_MM taken at once.
        at_cap = math.hypot(2.0, 2.0) / speed
        assert reached <= at_cap + P.servo_wall_s * math.log(2.0 / FINAL_MM) + 2 * CYCLE, (speed, reached)


def test_setpoint_deadman_trips_after_its_timeout_but_a_stall_of_the_loop_counts_two_cycles():
    r = run()
    r.offer(0.0, sp(1, [0.0, 0.0, 0.0]))
    t = 0.0
    while t < 0.1 - 1e-9:  # silent, the loop running every cycle
        t += CYCLE
        assert r.deadman(t) is None, t
        r.last_cycle = t
    t += CYCLE
    why = r.deadman(t)
    assert why is not None and "no setpoint on base/servo for 0.120 s" in why
    # The loop itself stalls 0.3 s (the whole machine did): that gap counts two cycles, not 0.3 s.
    r = run()
    r.offer(0.0, sp(1, [0.0, 0.0, 0.0]))
    for t in (0.02, 0.04):
        assert r.deadman(t) is None
        r.last_cycle = t
    assert r.deadman(0.34) is None  # 0.04 + 2 cycles = 0.08 s of silence heard
    r.last_cycle = 0.34
    assert r.deadman(0.38) is not None  # listening again: 0.08 + 0.04 s
    # Before the first setpoint the timeout runs from the start.
    r = run()
    assert r.deadman(0.02) is None
    r.last_cycle = 0.02
    for t in (0.04, 0.06, 0.08, 0.10):
        assert r.deadman(t) is None
        r.last_cycle = t
    assert r.deadman(0.12) is not None


class ServoStage(FakeStage):
    def send_command(self, cmd: StageCommand) -> float:
        if isinstance(cmd, Servo):
            if self.refuse is not None:
                raise self.refuse
            self.r.moving = True
            self.sent.append(cmd)
            return 0.0
        return super().send_command(cmd)


class Rig:
    def __init__(self) -> None:
        self.now = 0.0
        self.b = ServoStage()
        self.c = Controller(P, self.b, WallClock(), "fake", lambda: self.now)
        self.c.enabled, self.c.status = True, BaseStatus.IDLE

    def servo(self, **kw: object) -> str:
        r = BaseRequest(id="s1", stamp_ns=0, seq=0, cmd=BaseCmd.SERVO, client="task", **kw)  # type: ignore[arg-type]
        self.c.apply(r, "tok")
        return r.id

    def cycle(self, *setpoints: BaseServo) -> None:
        self.now += CYCLE
        self.c.servo_cycle([(self.now, encode(s)) for s in setpoints])
        self.c.cycle()


def test_controller_one_exchange_a_cycle_stop_ends_the_setpoints_and_refusals_fault():
    g = Rig()
    g.servo(speed_mm_s=10.0, travel_mm=3.0)
    assert len(g.b.sent) == 1 and isinstance(g.b.sent[0], Servo) and g.b.sent[0].target_mm == (0.0, 0.0, 0.0)
    g.cycle()  # the start cycle's exchange was the servo's first: no second one
    assert len(g.b.sent) == 1 and g.c.status is BaseStatus.MOVING
    for k in range(3):
        g.cycle(sp(k, [0.0, 0.0, 0.3 * (k + 1)]))
        assert len(g.b.sent) == 2 + k and isinstance(g.b.sent[-1], Servo)
    st = g.c.state(0, 0, 50.0, 0)
    # 10 mm/s over the time since the first setpoint was sent (0 s, then 40, 60, 80 ms): 0.3, 0.5, 0.7 mm
    assert st.servo_seq == 2 and st.servo_target_mm == [0.0, 0.0, 0.7] and st.servo_limited
    with pytest.raises(RequestFailed) as ei:
        g.servo()
    assert ei.value.code == "busy"
    g.c.apply(BaseRequest(id="x", stamp_ns=0, seq=0, cmd=BaseCmd.STOP, client="task"), "stop")
    assert isinstance(g.b.sent[-1], Stop)
    n = len(g.b.sent)
    g.cycle(sp(9, [0.0, 0.0, 2.0]))  # after the stop: dropped, nothing sent
    assert len(g.b.sent) == n and g.c.motion is None and g.c.servo is None
    assert g.c.events[-1].reason is DoneReason.STOPPED and "3 setpoints" in g.c.events[-1].detail
    assert g.c.state(0, 0, 50.0, 0).servo_target_mm is None and g.c.sorter.dropped == 1
    # A setpoint the controller refuses (a bug: inside our limits) is a fault, the stage stopped.
    g = Rig()
    g.servo()
    g.cycle()
    g.b.refuse = Refused("out_of_range", "beyond the soft limits")
    g.cycle(sp(1, [0.0, 0.0, 0.5]))
    assert g.c.status is BaseStatus.FAULT and "refused the servo setpoint" in (g.c.fault or "")
    assert g.c.events[-1].reason is DoneReason.FAULT


def test_controller_setpoint_deadman_is_a_quick_stop_with_reason_deadman():
    g = Rig()
    g.servo()
    g.cycle()
    g.cycle(sp(1, [0.0, 0.0, 0.1]))
    n = len(g.b.sent)
    while not isinstance(g.b.sent[-1], Stop):
        g.cycle()
        assert g.now < 0.5
    assert g.now - 2 * CYCLE >= P.servo_timeout_s - 1e-9  # the last setpoint came at 2 cycles
    assert len(g.b.sent) - n <= round(P.servo_timeout_s / CYCLE) + 1
    g.cycle()
    assert g.c.motion is None and g.c.status is BaseStatus.IDLE
    assert g.c.events[-1].reason is DoneReason.DEADMAN and "no setpoint on base/servo" in g.c.events[-1].detail
