"""Blended joint plans through via points: never at rest at a via, within every limit, bad vias refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.robot_model import plan as pl
from services.robot_model.robot import DEFAULT_CONFIG, load_model

MODEL = load_model(DEFAULT_CONFIG)
LIM = math.radians(80.0)
angle = st.floats(-LIM, LIM, allow_nan=False)
alpha = st.tuples(angle, angle, angle, angle).map(list)
CABLES = pl.CableLimits(np.full(8, 40.0), np.full(8, 400.0), np.full(8, 20_000.0))
V, A, J, HZ = 0.6, 1.5, 20.0, 500.0
SLACK = 1.03


def plan(start, target, via, blend=True, cables=None) -> pl.Plan:
    return pl.plan_joint(MODEL, start, target, via=via, max_speed=V, max_accel=A, max_jerk=J, rate_hz=HZ,
                         blend_via=blend, cable_limits=cables, max_setpoints=10**6)


def speed_at(p: pl.Plan, t: float) -> np.ndarray:
    k = round(t * HZ)
    return np.abs(p.alpha[min(k + 1, len(p.t_s) - 1)] - p.alpha[max(k - 1, 0)]) * HZ / 2


def within_limits(p: pl.Plan) -> None:
    if len(p.t_s) < 4:
        return
    h = 1 / HZ
    v = np.diff(p.alpha, axis=0) / h
    a = np.diff(p.alpha, 2, axis=0) / h**2
    j = np.diff(p.alpha, 3, axis=0) / h**3
    assert np.abs(v).max() <= V * (1 + 1e-6)
    assert np.abs(a).max() <= A * SLACK
    assert np.abs(j).max() <= J * SLACK
    assert (np.abs(p.alpha) <= MODEL.limit + 1e-12).all()


# A survey-like sweep: section 4 keeps bending one way while the others move, so nothing needs to stop.
SWEEP = ([0.0, 0.0, 0.0, 0.0], [0.3, 0.4, -0.2, 1.0], [[0.1, 0.1, 0.0, 0.2], [0.2, 0.25, -0.1, 0.5],
                                                      [0.25, 0.35, -0.15, 0.8]])


def test_a_blended_sweep_passes_every_via_without_stopping_and_is_faster_than_stop_and_go() -> None:
    start, target, via = SWEEP
    p = plan(start, target, via)
    stopgo = plan(start, target, via, blend=False)
    assert len(p.via_t_s) == 3 and (np.diff(p.via_t_s) > 0).all()
    for k, t in enumerate(p.via_t_s):
        # At the via: exactly there, and moving (section 4 never reverses).
        i = round(t * HZ)
        assert np.abs(p.alpha[i] - via[k]).max() < V / HZ * 1.01
        assert speed_at(p, float(t))[3] > 0.1, f"at rest at via {k}"
        assert speed_at(stopgo, float(stopgo.via_t_s[k])).max() < 0.02  # stop-and-go stops there
    within_limits(p)
    np.testing.assert_array_equal(p.alpha[-1], target)
    assert p.duration_s < 0.8 * stopgo.duration_s


@settings(max_examples=25, deadline=None)
@given(alpha, alpha, st.lists(alpha, min_size=1, max_size=4))
def test_any_blended_plan_stays_within_limits_and_reaches_every_waypoint(start, target, via) -> None:
    p = plan(start, target, via, cables=CABLES)
    within_limits(p)  # the cable scaling only slows it down
    np.testing.assert_array_equal(p.alpha[0], start)
    np.testing.assert_array_equal(p.alpha[-1], target)
    # Each via is on the path: at its time the plan is there (within one setpoint's travel).
    for k, t in enumerate(p.via_t_s):
        i = round(t * HZ)
        assert np.abs(p.alpha[i] - via[k]).max() <= V * p.scale / HZ * 1.01
    # Never slower than stopping at every via (the same limits).
    assert p.duration_s <= plan(start, target, via, blend=False, cables=CABLES).duration_s + 2 / HZ


def test_reversing_every_joint_at_a_via_stops_there() -> None:
    p = plan([0, 0, 0, 0], [0, 0, 0, 0], [[0.3, 0.3, 0.3, 0.3]])
    t = float(p.via_t_s[0])
    assert speed_at(p, t).max() < 0.02  # the only way through a full reversal is at rest
    within_limits(p)


def test_bad_vias_are_refused_naming_them() -> None:
    with pytest.raises(pl.PlanError, match=r"via 1: section s2 = 100.268 deg is beyond the limit"):
        plan([0, 0, 0, 0], [0.1, 0, 0, 0], [[0.1, 0.1, 0, 0], [0, 1.75, 0, 0]])
    with pytest.raises(ValueError, match="via 0 must be 4 finite angles"):
        plan([0, 0, 0, 0], [0.1, 0, 0, 0], [[0.1, math.nan, 0, 0]])
    with pytest.raises(ValueError, match="via 0 must be 4 finite angles"):
        plan([0, 0, 0, 0], [0.1, 0, 0, 0], [[0.1, math.inf, 0, 0]])
    with pytest.raises(ValueError, match="at most 16 via points, got 17"):
        plan([0, 0, 0, 0], [0.1, 0, 0, 0], [[0.01 * k, 0, 0, 0] for k in range(17)])
    with pytest.raises(ValueError, match="via must be a list of 4-angle waypoints"):
        plan([0, 0, 0, 0], [0.1, 0, 0, 0], [[0.1, 0, 0]])


def test_repeated_waypoints_are_passed_once() -> None:
    p = plan([0, 0, 0, 0], [0.2, 0.2, 0.2, 0.2], [[0.1, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1], [0.2] * 4])
    assert p.via_t_s[0] == p.via_t_s[1] and p.via_t_s[2] == pytest.approx(p.duration_s, abs=1 / HZ)
    within_limits(p)
