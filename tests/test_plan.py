"""Ruckig motion plans: every limit kept (angles, cables), targets reached exactly, errors named, nothing planned."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.robot_model import ik
from services.robot_model import model as m
from services.robot_model import plan as pl
from services.robot_model.robot import DEFAULT_CONFIG, load_model

MODEL = load_model(DEFAULT_CONFIG)
LIM = math.radians(85.0)
angle = st.floats(-LIM, LIM, allow_nan=False)
alphas = st.tuples(angle, angle, angle, angle).map(np.array)
CABLES = pl.CableLimits(np.full(8, 40.0), np.full(8, 400.0), np.full(8, 20_000.0))
SLACK = 1.02  # finite differences of sampled setpoints against continuous limits


def derivs(x: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.diff(x, axis=0) / h, np.diff(x, 2, axis=0) / h**2, np.diff(x, 3, axis=0) / h**3)


def dense_joint(a0, a1, v, a, j, **kw) -> tuple[pl.Plan, float]:
    """A plan at 1 kHz: its finite differences are the trajectory's derivatives to within a percent."""
    return pl.plan_joint(MODEL, a0, a1, max_speed=v, max_accel=a, max_jerk=j, rate_hz=1000.0, max_setpoints=10**6,
                         **kw), 1e-3


@settings(max_examples=30, deadline=None)
@given(alphas, alphas, st.floats(0.05, 3.0), st.floats(0.1, 20.0), st.floats(1.0, 200.0))
def test_joint_plan_respects_every_limit_and_ends_exactly_at_the_target(a0, a1, vmax, amax, jmax) -> None:
    p, h = dense_joint(a0, a1, vmax, amax, jmax)
    assert np.allclose(np.diff(p.t_s), h)
    assert np.array_equal(p.alpha[0], a0) and np.array_equal(p.alpha[-1], a1)
    assert (np.abs(p.alpha) <= MODEL.limit + 1e-12).all()
    if len(p.t_s) > 4:
        v, acc, jerk = derivs(p.alpha, h)
        assert np.abs(v).max() <= vmax * (1 + 1e-6)
        assert np.abs(acc).max() <= amax * SLACK
        assert np.abs(jerk).max() <= jmax * SLACK
        # Synchronised: every moving joint has covered the same fraction of its travel at every setpoint (a
        # straight line in joint space), so they all start together and arrive together, at the end.
        moving = np.abs(a1 - a0) > 1e-3
        if moving.any():
            frac = (p.alpha[:, moving] - a0[moving]) / (a1 - a0)[moving]
            np.testing.assert_allclose(frac, frac[:, :1].repeat(frac.shape[1], axis=1), atol=1e-9)
            assert (frac <= 1.0 + 1e-12).all() and (np.diff(frac[:, 0]) >= -1e-12).all()
    assert np.allclose(p.cable_mm, m.cable_lengths_batch(MODEL, p.alpha))
    assert math.isclose(p.duration_s, p.t_s[-1])


@settings(max_examples=20, deadline=None)
@given(alphas, alphas)
def test_fast_joint_limits_are_scaled_until_every_cable_is_within_its_motor(a0, a1) -> None:
    p = pl.plan_joint(MODEL, a0, a1, max_speed=5.0, max_accel=50.0, max_jerk=1000.0, rate_hz=500.0,
                      cable_limits=CABLES)
    assert 0 < p.scale <= 1.0
    if len(p.t_s) > 4:
        v, acc, jerk = derivs(p.cable_mm, 1 / 500.0)
        assert (np.abs(v).max(axis=0) <= CABLES.speed_mm_s).all()
        assert (np.abs(acc).max(axis=0) <= CABLES.accel_mm_s2 * SLACK).all()
        assert (np.abs(jerk).max(axis=0) <= CABLES.jerk_mm_s3 * SLACK).all()
    np.testing.assert_array_equal(p.alpha[-1], a1)


def test_slow_limits_are_not_scaled_and_the_plan_is_time_optimal() -> None:
    a0, a1 = np.zeros(4), np.array([0.3, -0.5, 0.7, 0.2])
    p = pl.plan_joint(MODEL, a0, a1, max_speed=0.6, max_accel=1.5, max_jerk=20.0, rate_hz=50.0, cable_limits=CABLES)
    assert p.scale == 1.0
    # 0.7 rad at 0.6 rad/s, 1.5 rad/s^2, 20 rad/s^3: the jerk-limited profile lasts 0.7/0.6 + 0.6/1.5 + 1.5/20.
    assert p.duration_s == pytest.approx(0.7 / 0.6 + 0.6 / 1.5 + 1.5 / 20, abs=0.02)


def test_time_scaling_is_ruckig_within_limits_and_cruises() -> None:
    t, s = pl.time_scaling(100.0, 50.0, 100.0, 1000.0, 1000.0)  # cruise at 50 mm/s
    assert math.isclose(t[-1], 100 / 50 + 50 / 100 + 100 / 1000, abs_tol=2e-3) and s[-1] == 100.0
    assert np.diff(s).max() * 1000 == pytest.approx(50.0, rel=1e-6)
    t, s = pl.time_scaling(1.0, 50.0, 100.0, 1e7, 1000.0)  # short, all but acceleration-limited: triangular
    assert math.isclose(t[-1], 0.2, abs_tol=2e-3) and np.diff(s).max() * 1000 < 11.0
    t, s = pl.time_scaling(0.0, 1.0, 1.0, 1.0, 10.0)
    assert t.tolist() == [0.0] and s.tolist() == [0.0]


@pytest.mark.parametrize("swab", [False, True])
def test_cartesian_line_is_straight_within_limits_and_reaches_target(swab: bool) -> None:
    a0 = np.radians([10.0, 20.0, -15.0, 25.0])
    p0 = m.tool_pose(MODEL, a0, swab)[:3, 3]
    target = m.tool_pose(MODEL, np.radians([25.0, 5.0, -5.0, 35.0]), swab)[:3, 3]
    vmax, amax, jmax = 40.0, 200.0, 2000.0
    p = pl.plan_cartesian(MODEL, a0, target, max_speed=vmax, max_accel=amax, max_jerk=jmax, rate_hz=100.0,
                          swab_held=swab, cable_limits=CABLES)
    assert np.linalg.norm(p.tool_point_mm[-1] - target) <= 1e-9
    assert np.allclose(p.tool_point_mm[0], p0)
    unit = (target - p0) / np.linalg.norm(target - p0)
    off = p.tool_point_mm - p0
    assert np.abs(off - (off @ unit)[:, None] * unit).max() <= 1e-6  # stays on the line
    v, acc, jerk = derivs(p.tool_point_mm, 0.01)
    assert np.linalg.norm(v, axis=1).max() <= vmax * (1 + 1e-6)
    assert np.linalg.norm(acc, axis=1).max() <= amax * SLACK
    assert np.linalg.norm(jerk, axis=1).max() <= jmax * SLACK
    assert (np.abs(p.alpha) <= MODEL.limit).all()
    assert np.abs(np.diff(p.alpha, axis=0)).max() < math.radians(2.0)
    assert np.allclose(p.cable_mm, m.cable_lengths_batch(MODEL, p.alpha))
    peak = (np.abs(np.diff(p.cable_mm, axis=0)) / 0.01).max(axis=0)
    assert np.allclose(p.max_cable_speed_mm_s, peak) and (peak <= CABLES.speed_mm_s).all()


def test_cartesian_with_direction_turns_the_tool_axis() -> None:
    a0 = np.radians([10.0, 20.0, -15.0, 25.0])
    goal = m.tool_pose(MODEL, np.radians([20.0, 10.0, -5.0, 30.0]))
    p = pl.plan_cartesian(MODEL, a0, goal[:3, 3], direction=goal[:3, 2], max_speed=30, max_accel=100, rate_hz=50)
    end = m.tool_pose(MODEL, p.alpha[-1])
    assert np.linalg.norm(end[:3, 3] - goal[:3, 3]) < 0.01
    assert math.acos(min(1.0, float(end[:3, 2] @ goal[:3, 2]))) < math.radians(1.0)


def test_cartesian_leaving_workspace_names_first_bad_waypoint() -> None:
    a0 = np.radians([0.0, 0.0, 10.0, 0.0])
    far = np.array([0.0, 0.0, 400.0])
    with pytest.raises(pl.PlanError, match=r"waypoint \d+ at t=") as e:
        pl.plan_cartesian(MODEL, a0, far, max_speed=100, max_accel=500, rate_hz=50)
    err = e.value
    assert err.index is not None and err.index > 0 and err.t_s == pytest.approx(err.index / 50)
    assert "unreachable" in str(err)
    # The waypoint before it is reachable: the error really is the first one.
    p0 = m.tool_pose(MODEL, a0)[:3, 3]
    _t, s = pl.time_scaling(float(np.linalg.norm(far - p0)), 100, 500, pl.DEFAULT_JERK_MM_S3, 50)
    prev = p0 + s[err.index - 1] / s[-1] * (far - p0)
    assert ik.solve_ik(MODEL, prev, alpha0=a0).reachable


def test_a_target_beyond_a_joint_limit_is_refused_naming_the_section() -> None:
    with pytest.raises(pl.PlanError, match=r"target_alpha: section s3 = 114.592 deg is beyond the limit"):
        pl.plan_joint(MODEL, np.zeros(4), [0.0, 0.0, 2.0, 0.0], max_speed=1.0, max_accel=2.0, rate_hz=100)


def test_plan_errors_and_bad_inputs() -> None:
    with pytest.raises(pl.PlanError, match="setpoints"):
        pl.plan_joint(MODEL, np.zeros(4), np.full(4, 1.0), max_speed=1e-3, max_accel=1.0, rate_hz=1000)
    with pytest.raises(ValueError, match="max_speed"):
        pl.plan_joint(MODEL, np.zeros(4), np.zeros(4), max_speed=-1.0, max_accel=1.0, rate_hz=10)
    with pytest.raises(ValueError, match="max_jerk"):
        pl.plan_joint(MODEL, np.zeros(4), np.zeros(4), max_speed=1.0, max_accel=1.0, max_jerk=math.inf, rate_hz=10)
    with pytest.raises(ValueError, match="rate_hz"):
        pl.plan_joint(MODEL, np.zeros(4), np.full(4, 0.1), max_speed=1.0, max_accel=1.0, rate_hz=math.nan)
    with pytest.raises(ValueError, match="start section s1"):
        pl.plan_joint(MODEL, [3.0, 0, 0, 0], np.zeros(4), max_speed=1.0, max_accel=1.0, rate_hz=10)
    with pytest.raises(ValueError, match="target_alpha must be 4 finite"):
        pl.plan_joint(MODEL, np.zeros(4), [0, math.inf, 0, 0], max_speed=1.0, max_accel=1.0, rate_hz=10)
    with pytest.raises(ValueError, match="target must be"):
        pl.plan_cartesian(MODEL, np.zeros(4), [0, np.nan, 0], max_speed=1.0, max_accel=1.0, rate_hz=10)
    with pytest.raises(ValueError, match="max_jerk"):
        pl.plan_cartesian(MODEL, np.zeros(4), [0, 0, 250], max_speed=1.0, max_accel=1.0, max_jerk=0.0, rate_hz=10)
    one = pl.plan_joint(MODEL, np.zeros(4), np.zeros(4), max_speed=1.0, max_accel=1.0, rate_hz=10)
    assert len(one.t_s) == 1 and one.duration_s == 0.0


@settings(max_examples=15, deadline=None)
@given(alphas, alphas, st.sampled_from([50.0, 100.0]))
def test_a_cable_limited_plan_passes_the_motors_own_trajectory_check(a0, a1, hz) -> None:
    """What the kinematics service returns, the motors accept: speed and acceleration per setpoint (with the
    motors' 2 % slack, from rest into the first setpoint and back to rest after the last)."""
    from services.motors.profile import check_track

    p = pl.plan_joint(MODEL, a0, a1, max_speed=5.0, max_accel=50.0, max_jerk=2000.0, rate_hz=hz,
                      cable_limits=CABLES)
    check_track(p.t_s, p.cable_mm, CABLES.speed_mm_s, CABLES.accel_mm_s2, 0.02, [f"c{i}" for i in range(8)],
                np.ones(8))
