"""The simulated base stage in-process: Ruckig profiles within v/a/j, blended paths, controlled stops, its link."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.interfaces.platform import BaseSegment
from services.interfaces.sim_stage import SimStageCmd, SimStageRequest
from services.sim.link import StageLink
from services.sim.stage import BaseStage, StageError, StageParams
from services.sim.stage_motion import stop_time_s
from services.station.station import load_station

from .conftest import ROOT

STATION = load_station(ROOT / "configs/station.toml")
P = StageParams()
DT = 0.001  # sampling step: the profiles are exact polynomials, so finite differences are this accurate
TOL = 1e-6


def stage(start: str = "home") -> BaseStage:
    return BaseStage(STATION, P, start)


class Samples:
    """The stage stepped at DT until it rests: time, world position, world velocity (x, y, z), yaw."""

    def __init__(self, st: BaseStage, limit_s: float = 30.0, stop_at_s: float | None = None) -> None:
        t, ts, pos, vel, yaw = 0.0, [0.0], [st.pos.copy()], [np.zeros(3)], [st.yaw]
        self.arrived = False
        while st.moving and t < limit_s:
            if stop_at_s is not None and t >= stop_at_s and not st.stopping:
                self.stop_index = len(ts) - 1
                st.stop()
            self.arrived = st.step(DT) or self.arrived
            t += DT
            ts.append(t)
            pos.append(st.pos.copy())
            vel.append(st.velocity_world())
            yaw.append(st.yaw)
        assert not st.moving, "the stage did not come to rest"
        self.t, self.pos, self.vel, self.yaw = np.array(ts), np.array(pos), np.array(vel), np.array(yaw)
        self.speed = np.linalg.norm(self.vel, axis=1)
        self.acc = np.diff(self.vel, axis=0) / DT
        self.jerk = np.diff(self.acc, axis=0) / DT

    def assert_within_limits(self, stop_index: int | None = None) -> None:
        """Per axis: |a| <= accel, |j| <= jerk (finite differences never exceed the true maximum); from
        `stop_index` on (a controlled stop) the quick-stop limits."""
        n = len(self.acc) if stop_index is None else stop_index
        acc, jerk = np.abs(self.acc[:n]), np.abs(self.jerk[:max(n - 1, 0)])
        assert acc.max() <= P.accel_mm_s2 * (1 + 1e-6) + 1e-6, acc.max()
        assert jerk.max() <= P.jerk_mm_s3 * (1 + 1e-6) + 1e-3, jerk.max()
        if stop_index is not None:
            acc, jerk = np.abs(self.acc[stop_index:]), np.abs(self.jerk[stop_index:])
            assert acc.max() <= P.stop_accel_mm_s2 * (1 + 1e-6) + 1e-6, acc.max()
            assert jerk.max() <= P.stop_jerk_mm_s3 * (1 + 1e-6) + 1e-3, jerk.max()


def test_goto_is_jerk_limited_and_synchronised():
    st = stage("home")
    dur = st.goto("patient")
    # Rest to rest over 470 mm at 250 mm/s, 500 mm/s^2, 5000 mm/s^3: 470/250 + 250/500 + 500/5000 s.
    assert dur == pytest.approx(470.0 / 250.0 + 0.5 + 0.1, rel=1e-6)
    with pytest.raises(StageError) as ei:
        st.goto("home")
    assert ei.value.code == "busy"
    s = Samples(st)
    assert s.arrived and s.t[-1] == pytest.approx(dur, abs=DT)
    assert s.speed.max() <= P.transfer_speed_mm_s * (1 + 1e-9) and s.speed.max() > 0.99 * P.transfer_speed_mm_s
    s.assert_within_limits()
    np.testing.assert_allclose(st.offset(), 0.0, atol=1e-9)
    # Straight: every sample on the line from the start to the end.
    a, b = s.pos[0], s.pos[-1]
    u = (b - a) / np.linalg.norm(b - a)
    off_line = (s.pos - a) - np.outer((s.pos - a) @ u, u)
    assert np.abs(off_line).max() < 1e-6
    assert st.velocity().tolist() == [0.0, 0.0, 0.0]


def test_move_ramps_up_and_down_and_never_exceeds_its_speed():
    st = stage("patient")
    dur = st.move([3.0, -4.0, 12.0], 50.0)
    s = Samples(st)
    assert s.arrived and s.t[-1] == pytest.approx(dur, abs=DT)
    assert s.speed.max() <= 50.0 * (1 + 1e-9)
    assert s.speed[1] < 1.0  # no instantaneous start: the first millisecond is a jerk ramp
    s.assert_within_limits()
    np.testing.assert_allclose(st.offset(), [3.0, -4.0, 12.0], atol=1e-9)
    assert dur > 13.0 / 50.0  # the ramps cost a little over constant speed


def test_path_approach_fast_then_press_slow_without_stopping():
    st = stage("patient")
    dur = st.path([([0.0, 0.0, 60.0], 100.0), ([0.0, 0.0, 12.0], 8.0)])
    prof = st.profile
    assert prof is not None and prof.junction_mm_s == [pytest.approx(8.0)]
    t_junction = prof.segment_ends_s[0]
    s = Samples(st)
    assert s.arrived and s.t[-1] == pytest.approx(dur, abs=DT)
    s.assert_within_limits()
    z = np.array([st.offset(p)[2] for p in s.pos])
    first, second = z < 60.0 - 1e-9, z > 60.0 + 1e-9
    assert s.speed[first].max() <= 100.0 * (1 + 1e-9) and s.speed[first].max() > 90.0
    assert s.speed[second].max() <= 8.0 * (1 + 1e-9)  # the slow segment's speed is never exceeded in it
    k = round(t_junction / DT)
    assert z[k] == pytest.approx(60.0, abs=0.01) and s.speed[k] == pytest.approx(8.0, abs=0.01)
    assert s.speed[(s.t > 0.1) & (s.t < dur - 0.1)].min() > 7.9  # never stops on the way (ramps: 0.08 s)
    # It slowed down inside the fast segment, before the junction: monotone approach to 8 mm/s.
    decel = s.speed[(s.t > t_junction - 0.3) & (s.t <= t_junction)]
    assert np.all(np.diff(decel) <= 1e-9)
    stop_and_go = BaseStage(STATION, P, "patient")
    both = stop_and_go.move([0.0, 0.0, 60.0], 100.0)
    Samples(stop_and_go)
    both += stop_and_go.move([0.0, 0.0, 12.0], 8.0)
    assert dur < both


def test_path_lift_slow_then_fast_accelerates_only_after_the_slow_segment():
    st = stage("swab_holder")
    dur = st.path([([0.0, 0.0, 40.0], 8.0), ([0.0, 0.0, 80.0], 100.0)])
    s = Samples(st)
    assert s.arrived and s.t[-1] == pytest.approx(dur, abs=DT)
    z = np.array([st.offset(p)[2] for p in s.pos])
    assert s.speed[z < 40.0 - 1e-9].max() <= 8.0 * (1 + 1e-9)
    assert s.speed[z > 40.0].max() > 90.0
    s.assert_within_limits()
    np.testing.assert_allclose(st.offset(), [0.0, 0.0, 120.0], atol=1e-9)


def test_path_corner_is_an_exact_stop_and_both_segments_stay_straight():
    st = stage("swab_holder")
    a, b = np.array([50.0, 20.0, 0.0]), np.array([0.0, 0.0, -20.0])
    dur = st.path([(a, 20.0), (b, 8.0)])
    prof = st.profile
    assert prof is not None and prof.junction_mm_s == [0.0]
    t_junction = prof.segment_ends_s[0]
    s = Samples(st)
    s.assert_within_limits()
    off = np.array([st.offset(p) for p in s.pos])
    k = round(t_junction / DT)
    np.testing.assert_allclose(off[k], a, atol=1e-6)
    assert s.speed[k] == pytest.approx(0.0, abs=1e-3)  # k is within DT / 2 of the stop
    u = a / np.linalg.norm(a)
    before, after = off[: k + 1], off[k:]
    assert np.abs(before - np.outer(before @ u, u)).max() < 1e-6 and s.speed[:k].max() <= 20.0 * (1 + 1e-9)
    assert np.abs(after[:, :2] - a[:2]).max() < 1e-6 and s.speed[k:].max() <= 8.0 * (1 + 1e-9)
    np.testing.assert_allclose(off[-1], a + b, atol=1e-9)
    # As fast as two moves, without the host's round trip between them.
    two = BaseStage(STATION, P, "swab_holder")
    both = two.move(a, 20.0)
    Samples(two)
    assert dur == pytest.approx(both + two.move(b, 8.0), rel=1e-9)


def test_path_nearly_straight_on_still_blends():
    st = stage("patient")
    tilt = math.radians(0.05)  # below COLLINEAR_DEG: a computed axis that is straight on up to rounding
    st.path([([0.0, 0.0, 40.0], 50.0), ([20.0 * math.sin(tilt), 0.0, 20.0 * math.cos(tilt)], 8.0)])
    assert st.profile is not None and st.profile.junction_mm_s == [pytest.approx(8.0)]
    s = Samples(st)
    s.assert_within_limits()
    assert s.speed[(s.t > 0.1) & (s.t < s.t[-1] - 0.1)].min() > 7.9


def test_a_reversal_stops_at_the_turn():
    st = stage("patient")
    st.path([([5.0, 0.0, 0.0], 8.0), ([-5.0, 0.0, 0.0], 8.0)])
    assert st.profile is not None and st.profile.junction_mm_s == [0.0]
    Samples(st).assert_within_limits()
    np.testing.assert_allclose(st.offset(), 0.0, atol=1e-9)


def test_stop_mid_path_decelerates_within_the_limits_and_holds():
    st = stage("patient")
    st.path([([0.0, 0.0, 60.0], 100.0), ([0.0, 0.0, 12.0], 8.0)])
    s = Samples(st, stop_at_s=0.5)
    i = s.stop_index
    v0 = s.speed[i]
    assert v0 > 50.0 and not s.arrived
    s.assert_within_limits(stop_index=i)
    assert np.all(np.diff(s.speed[i:]) <= 1e-9)  # only slows down
    took = s.t[-1] - s.t[i]
    assert took == pytest.approx(stop_time_s(v0, P.limits()), abs=2 * DT) and took < 1.0  # stop_timeout_s
    assert s.speed[-1] == 0.0 and st.velocity().tolist() == [0.0, 0.0, 0.0]
    assert st.offset()[2] < 60.0 and np.abs(st.offset()[:2]).max() < 1e-9  # stopped on the line
    assert st.stop() == 0.0 and not st.moving  # a stop at rest is nothing


def test_bad_paths_are_refused_by_segment_and_nothing_moves():
    st = stage("patient")
    before = st.pos.copy()
    cases = [
        ([([0.0, 0.0, 1.0], 8.0)] * 17, "bad_request", "1..16"),
        ([([0.0, 0.0, 1.0], 8.0), ([0.0, 0.0, 0.0], 8.0)], "bad_request", "segment 2"),
        ([([0.0, 0.0, 1.0], 8.0), ([0.0, 0.0, 1.0], 300.0)], "out_of_range", "segment 2: speed 300"),
        ([([0.0, 0.0, 100.0], 50.0), ([0.0, 0.0, 100.0], 50.0)], "out_of_range", "segment 2"),
        ([([0.0, 0.0, math.nan], 8.0)], "bad_request", "finite"),
        ([([0.0, 0.0, 1.0], math.inf)], "bad_request", "finite"),
        ([], "bad_request", "1..16"),
    ]
    for segs, code, text in cases:
        with pytest.raises(StageError) as ei:
            st.path(segs)
        assert ei.value.code == code and text in str(ei.value), (segs, ei.value)
        assert not st.moving
    np.testing.assert_allclose(st.pos, before)


def test_link_path_stop_and_estop():
    now = [0.0]
    st = stage("patient")
    link = StageLink(st, 0.1, boot_ns=7, monotonic=lambda: now[0])

    def req(cmd: SimStageCmd, **kw):
        return link.handle(SimStageRequest(id="r", stamp_ns=0, seq=0, cmd=cmd, **kw), 0, 0)

    segs = [BaseSegment(delta_mm=[0.0, 0.0, 30.0], speed_mm_s=50.0), BaseSegment(delta_mm=[0.0, 0.0, 5.0],
                                                                                  speed_mm_s=8.0)]
    rep = req(SimStageCmd.PATH, segments=segs)
    assert rep.moving and rep.duration_s == pytest.approx(st.profile.duration)  # type: ignore[union-attr]
    with pytest.raises(StageError) as ei:
        req(SimStageCmd.PATH, segments=segs, delta_mm=[0.0, 0.0, 1.0])
    assert ei.value.code == "bad_request"
    for _ in range(20):
        st.step(0.02)
        now[0] += 0.02
        req(SimStageCmd.STATUS)
    v = req(SimStageCmd.STOP).velocity_mm_s[2]
    assert v > 0.0  # a controlled stop: still moving right after it
    with pytest.raises(StageError) as ei:
        req(SimStageCmd.MOVE, delta_mm=[0.0, 0.0, 1.0])
    assert ei.value.code == "busy" and "stopping" in str(ei.value)
    while st.moving:
        st.step(0.005)
    assert req(SimStageCmd.STATUS).velocity_mm_s == [0.0, 0.0, 0.0]
    # E-stop: at once, latched until clear.
    req(SimStageCmd.PATH, segments=segs)
    st.step(0.2)
    rep = req(SimStageCmd.ESTOP)
    assert rep.estop and not rep.moving and rep.velocity_mm_s == [0.0, 0.0, 0.0]
    with pytest.raises(StageError) as ei:
        req(SimStageCmd.PATH, segments=segs)
    assert ei.value.code == "estop"
    req(SimStageCmd.CLEAR)


def test_link_timeout_stops_by_itself_with_the_stop_ramp_and_latches():
    now = [0.0]
    st = stage("home")
    link = StageLink(st, 0.1, boot_ns=7, monotonic=lambda: now[0])

    def req(cmd: SimStageCmd, **kw):
        return link.handle(SimStageRequest(id="r", stamp_ns=0, seq=0, cmd=cmd, **kw), 0, 0)

    rep = req(SimStageCmd.MOVE, delta_mm=[0.0, 0.0, 100.0], speed_mm_s=20.0)
    assert rep.moving and rep.boot_ns == 7 and rep.link_timeout_s == 0.1 and not rep.estop and rep.fault is None
    assert rep.duration_s == pytest.approx(100.0 / 20.0 + 2.0 * math.sqrt(20.0 / P.jerk_mm_s3), rel=1e-6)
    for _ in range(10):  # polled within the timeout: keeps moving
        now[0] += 0.05
        st.step(0.05)
        assert link.check() is None
        req(SimStageCmd.STATUS)
    assert st.moving and st.speed() == pytest.approx(20.0)
    now[0] += 0.099
    assert link.check() is None
    now[0] += 0.002
    text = link.check()
    assert text is not None and "link timeout" in text and st.moving and st.stopping
    assert link.check() is None  # latched once, while it decelerates
    took = 0.0
    while st.moving:
        st.step(0.005)
        took += 0.005
    assert took == pytest.approx(stop_time_s(20.0, P.limits()), abs=0.006)
    with pytest.raises(StageError) as ei:
        req(SimStageCmd.MOVE, delta_mm=[0.0, 0.0, 1.0])
    assert ei.value.code == "fault"
    assert req(SimStageCmd.CLEAR).fault is None
    now[0] += 10.0
    assert link.check() is None and link.fault is None  # at rest a silent host is no fault
    with pytest.raises(StageError) as ei:
        req(SimStageCmd.GOTO)
    assert ei.value.code == "bad_request"
