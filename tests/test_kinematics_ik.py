"""Inverse kinematics: exact series-unit IK, full-robot IK, unreachable targets and path continuity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.robot_model import ik, series
from services.robot_model import model as m
from services.robot_model.robot import DEFAULT_CONFIG, load_model

MODEL = load_model(DEFAULT_CONFIG)
LIM = math.radians(85.0)
angle = st.floats(-LIM, LIM, allow_nan=False) | st.sampled_from([0.0, LIM, -LIM, 1e-12, -1e-9])
alphas = st.tuples(angle, angle, angle, angle).map(np.array)


@settings(max_examples=200, deadline=None)
@given(angle, angle)
def test_series_ik_inverts_fk_over_whole_range(a1: float, a2: float) -> None:
    p = series.series_fk(MODEL, [a1, a2])
    r = series.ik_series(MODEL, p[0])
    assert r.reachable.all()
    assert np.abs(r.alpha[0] - [a1, a2]).max() <= 1e-9
    assert r.residual_mm[0] <= 1e-9


def test_series_ik_vectorised_and_matches_full_model() -> None:
    rng = np.random.default_rng(3)
    A = rng.uniform(-LIM, LIM, (5000, 2))
    A[:4] = [[LIM, LIM], [-LIM, -LIM], [0, 0], [LIM, -LIM]]
    P = series.series_fk(MODEL, A)
    full = np.column_stack([A, np.zeros((len(A), 2))])
    ends = np.array([m.section_frames(MODEL, a)[1][:3, 3] for a in full[:50]])
    assert np.allclose(P[:50], ends, atol=1e-12)
    r = series.ik_series(MODEL, P)
    assert r.reachable.all()
    assert np.abs(r.alpha - A).max() <= 1e-9
    assert r.residual_mm.max() <= 1e-9


def test_series_ik_off_surface_gives_nearest_point() -> None:
    g = np.radians(np.linspace(-85, 85, 241))
    G1, G2 = np.meshgrid(g, g)
    surface = series.series_fk(MODEL, np.column_stack([G1.ravel(), G2.ravel()]))
    targets = np.array([[0.0, 0.0, 140.0], [30.0, 10.0, 80.0], [200.0, 0.0, 0.0], [0.0, 90.0, 60.0]])
    r = series.ik_series(MODEL, targets)
    assert not r.reachable.any()
    assert np.allclose(series.series_fk(MODEL, r.alpha), r.nearest)
    assert np.allclose(np.linalg.norm(r.nearest - targets, axis=1), r.residual_mm)
    brute = np.min(np.linalg.norm(surface[None] - targets[:, None], axis=2), axis=1)
    assert (r.residual_mm <= brute + 1e-6).all()  # at least as close as a 0.7 deg grid
    assert (np.abs(r.alpha) <= LIM + 1e-12).all()


def test_series_ik_bad_inputs() -> None:
    with pytest.raises(ValueError, match="shape"):
        series.ik_series(MODEL, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="row 1 is not finite"):
        series.ik_series(MODEL, [[0, 0, 100], [np.nan, 0, 100]])


@settings(max_examples=25, deadline=None)
@given(alphas, alphas, st.booleans())
def test_full_ik_reaches_fk_targets(alpha: np.ndarray, alpha0: np.ndarray, swab: bool) -> None:
    target = m.tool_pose(MODEL, alpha, swab)[:3, 3]
    r = ik.solve_ik(MODEL, target, alpha0=alpha0, swab_held=swab)
    assert r.reachable, r.reason
    assert r.position_residual_mm <= 1e-9
    assert np.linalg.norm(m.tool_pose(MODEL, r.alpha, swab)[:3, 3] - target) <= 1e-9
    assert np.allclose(r.cable_lengths, m.cable_lengths(MODEL, r.alpha))
    assert (np.abs(r.alpha) <= MODEL.limit).all()


@settings(max_examples=15, deadline=None)
@given(alphas, alphas)
def test_full_ik_with_direction_reaches_fk_pose(alpha: np.ndarray, alpha0: np.ndarray) -> None:
    T = m.tool_pose(MODEL, alpha)
    r = ik.solve_ik(MODEL, T[:3, 3], alpha0=alpha0, direction=T[:3, 2])
    assert r.reachable, r.reason
    assert r.position_residual_mm <= 1e-6
    assert r.direction_residual_rad <= 1e-6


def test_unreachable_targets_are_reported_with_nearest_point() -> None:
    r = ik.solve_ik(MODEL, [0.0, 0.0, 400.0])
    assert not r.reachable
    assert "outside the workspace" in r.reason
    assert np.allclose(r.tool_point, [0.0, 0.0, 260.0], atol=1e-6)  # straight robot + cup
    assert math.isclose(r.position_residual_mm, 140.0, abs_tol=1e-6)
    # Reachable point, impossible approach: straight up at full height cannot point down.
    r = ik.solve_ik(MODEL, [0.0, 0.0, 255.0], direction=[0.0, 0.0, -1.0])
    assert not r.reachable
    assert np.allclose(m.tool_pose(MODEL, r.alpha)[:3, 3], r.tool_point)


def test_continuity_along_a_smooth_path() -> None:
    # A closed loop that is reachable by construction (FK of a smooth joint loop); IK may choose
    # other angles along the redundancy, but must not jump.
    s = np.linspace(0, 2 * np.pi, 121)[:, None]
    a_path = np.radians([20.0, -10.0, 30.0, 15.0]) + np.radians([25.0, 20.0, -20.0, 30.0]) * np.sin(
        s + np.array([0.0, 1.0, 2.0, 3.0])
    )
    path = m.fk_positions(MODEL, a_path, swab_held=False)
    a_start = a_path[0]
    for solver in ("solve", "track"):
        a = a_start
        traj = [a]
        for p in path[1:]:
            r = ik.solve_ik(MODEL, p, alpha0=a) if solver == "solve" else ik.track_ik(MODEL, p, a)
            assert r.reachable and r.position_residual_mm <= 1e-9
            a = r.alpha
            traj.append(a)
        jumps = np.abs(np.diff(np.array(traj), axis=0)).max()
        assert jumps < math.radians(3.0), f"{solver}: joint jump {math.degrees(jumps):.2f} deg"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target": [0, 0]}, r"target must have shape \(3,\)"),
        ({"target": [0, np.nan, 200]}, "target is not finite"),
        ({"target": [0, 0, 200], "direction": [0, 0, 0]}, "direction must be a nonzero"),
        ({"target": [0, 0, 200], "direction": [np.inf, 0, 1]}, "direction is not finite"),
        ({"target": [0, 0, 200], "alpha0": [0, 0, 2.0, 0]}, "alpha0 section s3"),
        ({"target": [0, 0, 200], "pos_tol_mm": -1.0}, "pos_tol_mm"),
    ],
)
def test_full_ik_bad_inputs(kwargs: dict[str, object], match: str) -> None:
    target = kwargs.pop("target")
    with pytest.raises(ValueError, match=match):
        ik.solve_ik(MODEL, target, **kwargs)  # type: ignore[arg-type]
