"""Motion planning: limits, speed/acceleration bounds, end points and error reporting."""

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


def speeds(t: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dt = np.diff(t)
    v = np.diff(x, axis=0) / dt[:, None]
    acc = np.diff(x, 2, axis=0) / (dt[0] ** 2)
    return v, acc


@settings(max_examples=40, deadline=None)
@given(
    alphas,
    alphas,
    st.floats(0.05, 3.0),
    st.floats(0.1, 20.0),
    st.sampled_from([50.0, 100.0, 250.0]),
)
def test_joint_plan_respects_limits_and_ends_at_target(
    a0: np.ndarray, a1: np.ndarray, vmax: float, amax: float, hz: float
) -> None:
    p = pl.plan_joint(MODEL, a0, a1, max_speed=vmax, max_accel=amax, rate_hz=hz)
    assert np.allclose(np.diff(p.t_s), 1 / hz)
    assert np.array_equal(p.alpha[0], a0) and np.array_equal(p.alpha[-1], a1)
    assert (np.abs(p.alpha) <= MODEL.limit + 1e-12).all()
    if len(p.t_s) > 2:
        v, acc = speeds(p.t_s, p.alpha)
        assert np.abs(v).max() <= vmax * (1 + 1e-9)
        assert np.abs(acc).max() <= amax * (1 + 1e-6) + 1e-9
    assert np.allclose(p.cable_mm, m.cable_lengths_batch(MODEL, p.alpha))
    assert p.max_cable_speed_mm_s.shape == (8,)
    assert math.isclose(p.duration_s, p.t_s[-1])


def test_trapezoid_triangular_and_cruise() -> None:
    t, s = pl.trapezoid(100.0, 50.0, 100.0, 1000.0)  # cruise: 0.5 s ramps + 1.5 s at 50 mm/s
    assert math.isclose(t[-1], 2.5, abs_tol=1e-3) and s[-1] == 100.0
    assert np.diff(s).max() * 1000 == pytest.approx(50.0, rel=1e-6)
    t, s = pl.trapezoid(1.0, 50.0, 100.0, 1000.0)  # short: never reaches 50 mm/s
    assert math.isclose(t[-1], 0.2, abs_tol=1e-3)
    assert np.diff(s).max() * 1000 < 11.0
    t, s = pl.trapezoid(0.0, 1.0, 1.0, 10.0)
    assert t.tolist() == [0.0] and s.tolist() == [0.0]


@pytest.mark.parametrize("swab", [False, True])
def test_cartesian_line_is_straight_within_limits_and_reaches_target(swab: bool) -> None:
    a0 = np.radians([10.0, 20.0, -15.0, 25.0])
    p0 = m.tool_pose(MODEL, a0, swab)[:3, 3]
    target = m.tool_pose(MODEL, np.radians([25.0, 5.0, -5.0, 35.0]), swab)[:3, 3]
    vmax, amax = 40.0, 200.0
    p = pl.plan_cartesian(MODEL, a0, target, max_speed=vmax, max_accel=amax, rate_hz=100.0, swab_held=swab)
    assert np.linalg.norm(p.tool_point_mm[-1] - target) <= 1e-9
    assert np.allclose(p.tool_point_mm[0], p0)
    unit = (target - p0) / np.linalg.norm(target - p0)
    off = p.tool_point_mm - p0
    assert np.abs(off - (off @ unit)[:, None] * unit).max() <= 1e-6  # stays on the line
    v, acc = speeds(p.t_s, p.tool_point_mm)
    assert np.linalg.norm(v, axis=1).max() <= vmax * (1 + 1e-6)
    assert np.linalg.norm(acc, axis=1).max() <= amax * (1 + 1e-4)
    assert (np.abs(p.alpha) <= MODEL.limit).all()
    assert np.abs(np.diff(p.alpha, axis=0)).max() < math.radians(2.0)
    assert np.allclose(p.cable_mm, m.cable_lengths_batch(MODEL, p.alpha))
    peak = (np.abs(np.diff(p.cable_mm, axis=0)) / 0.01).max(axis=0)
    assert np.allclose(p.max_cable_speed_mm_s, peak)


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
    _t, s = pl.trapezoid(float(np.linalg.norm(far - m.tool_pose(MODEL, a0)[:3, 3])), 100, 500, 50)
    p0 = m.tool_pose(MODEL, a0)[:3, 3]
    prev = p0 + s[err.index - 1] / s[-1] * (far - p0)
    assert ik.solve_ik(MODEL, prev, alpha0=a0).reachable


def test_joint_plan_beyond_limit_names_first_waypoint() -> None:
    a0 = np.zeros(4)
    a1 = np.array([0.0, 0.0, 2.0, 0.0])  # s3 limit is 85 deg = 1.4835 rad
    with pytest.raises(pl.PlanError, match=r"section s3 .* beyond the limit") as e:
        pl.plan_joint(MODEL, a0, a1, max_speed=1.0, max_accel=2.0, rate_hz=100)
    _t, s = pl.trapezoid(2.0, 1.0, 2.0, 100)
    assert e.value.index == int(np.argmax(s > LIM + 1e-9))


def test_plan_errors_and_bad_inputs() -> None:
    with pytest.raises(pl.PlanError, match="setpoints"):
        pl.plan_joint(MODEL, np.zeros(4), np.full(4, 1.0), max_speed=1e-3, max_accel=1.0, rate_hz=1000)
    with pytest.raises(ValueError, match="max_speed"):
        pl.plan_joint(MODEL, np.zeros(4), np.zeros(4), max_speed=-1.0, max_accel=1.0, rate_hz=10)
    with pytest.raises(ValueError, match="rate_hz"):
        pl.plan_joint(MODEL, np.zeros(4), np.full(4, 0.1), max_speed=1.0, max_accel=1.0, rate_hz=math.nan)
    with pytest.raises(ValueError, match="start section s1"):
        pl.plan_joint(MODEL, [3.0, 0, 0, 0], np.zeros(4), max_speed=1.0, max_accel=1.0, rate_hz=10)
    with pytest.raises(ValueError, match="target must be"):
        pl.plan_cartesian(MODEL, np.zeros(4), [0, np.nan, 0], max_speed=1.0, max_accel=1.0, rate_hz=10)
    one = pl.plan_joint(MODEL, np.zeros(4), np.zeros(4), max_speed=1.0, max_accel=1.0, rate_hz=10)
    assert len(one.t_s) == 1 and one.duration_s == 0.0
