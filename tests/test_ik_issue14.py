"""Issue 14's IK: the five bug reproductions, the seed table and its workspace bound, the scalar kinematics."""

from __future__ import annotations

import math
import warnings

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.robot_model import fastkin, ik, seed, series
from services.robot_model import model as m
from services.robot_model.robot import DEFAULT_CONFIG, RobotModel, load_model

M = load_model(DEFAULT_CONFIG)
LIM = math.radians(85.0)
angle = st.floats(-LIM, LIM, allow_nan=False) | st.sampled_from([0.0, LIM, -LIM, 1e-12, -1e-9])
alphas = st.tuples(angle, angle, angle, angle).map(np.array)
unit = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1).map(np.array)


# ---------------------------------------------------------------- bug 1: track_ik's fallback
def test_bug1_track_ik_with_direction_never_leaves_the_position_target() -> None:
    prev = np.radians([10, -10, 10, -10])
    plain = ik.track_ik(M, [0, 0, 255], prev)
    assert plain.reachable and plain.position_residual_mm <= 1e-9
    r = ik.track_ik(M, [0, 0, 255], prev, direction=[0, 0, -1])
    assert r.position_residual_mm <= 1e-6  # was 1.87 mm off
    assert np.allclose(r.tool_point, [0, 0, 255], atol=1e-6)
    assert np.allclose(m.tool_pose(M, r.alpha)[:3, 3], r.tool_point, atol=1e-9)
    assert not r.reachable
    assert "direction not achievable" in r.reason


@settings(max_examples=40, deadline=None)
@given(alphas, alphas, unit)
def test_track_ik_result_is_on_target_or_says_what_failed(alpha: np.ndarray, prev: np.ndarray, u: np.ndarray) -> None:
    target = m.tool_pose(M, alpha)[:3, 3]
    r = ik.track_ik(M, target, prev, direction=u)
    assert np.allclose(m.tool_pose(M, r.alpha)[:3, 3], r.tool_point, atol=1e-9)
    if r.reachable:
        assert r.position_residual_mm <= 0.01 and r.direction_residual_rad <= math.radians(1.0)
    elif r.position_residual_mm > 0.01:
        assert "outside the workspace" in r.reason
    else:
        assert "direction not achievable" in r.reason


# ---------------------------------------------------------------- bug 2: the reason
def test_bug2_unachievable_direction_is_not_called_outside_the_workspace() -> None:
    r = ik.solve_ik(M, [0, 0, 255], direction=[0, 0, -1])
    assert not r.reachable
    assert "direction not achievable" in r.reason and "outside the workspace" not in r.reason
    assert f"{math.degrees(r.direction_residual_rad):.3f} deg" in r.reason  # names the best angle found
    assert r.position_residual_mm <= 0.01  # the position alone is reachable, and reached
    out = ik.solve_ik(M, [0, 0, 400], direction=[0, 0, 1])
    assert not out.reachable and "outside the workspace" in out.reason
    assert "nearest reachable tool point" in out.reason


# ---------------------------------------------------------------- bug 3: ik_series on far targets
def _brute_series_nearest(t: np.ndarray, n: int = 1701) -> float:
    g = np.linspace(-M.limit[0], M.limit[0], n)
    G1, G2 = np.meshgrid(g, g)
    P = series.series_fk(M, np.column_stack([G1.ravel(), G2.ravel()]))
    return float(np.min(np.linalg.norm(P - t, axis=1)))


def test_bug3_series_nearest_point_converges_on_far_targets() -> None:
    t = np.array([-105.82, 48.79, 113.28])
    r = series.ik_series(M, t)
    brute = _brute_series_nearest(t)
    assert r.residual_mm[0] <= brute + 1e-9  # was 48.8202 against 48.7891
    assert r.residual_mm[0] >= brute - 0.01  # a 0.1 deg grid is within 0.01 mm here
    rng = np.random.default_rng(7)
    far = rng.normal(size=(6, 3))
    far = far / np.linalg.norm(far, axis=1)[:, None] * rng.uniform(150, 400, (6, 1)) + [0, 0, 60]
    res = series.ik_series(M, far)
    for k, tk in enumerate(far):
        assert res.residual_mm[k] <= _brute_series_nearest(tk, 601) + 1e-9


# ---------------------------------------------------------------- bug 4: series_fk validation
@pytest.mark.parametrize(
    ("alpha", "match"),
    [
        ([np.nan, 0.0], "section s1 is not finite"),
        ([0.0, np.inf], "section s2 is not finite"),
        ([3.0, 0.0], "section s1 = 171.8873 deg is beyond the limit"),
        ([[0.0, 0.0], [0.2, -2.0]], "row 1 section s2 = -114.5916 deg is beyond the limit"),
        ([0.1, 0.1, 0.1], r"shape \(2,\) or \(N, 2\).*got \(3,\)"),
        ([0.1], r"got \(1,\)"),
        (np.zeros((4, 3)), r"got \(4, 3\)"),
    ],
)
def test_bug4_series_fk_rejects_bad_angles(alpha: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        series.series_fk(M, alpha)  # type: ignore[arg-type]


def test_series_fk_accepts_the_limits_and_both_shapes() -> None:
    one = series.series_fk(M, [LIM, -LIM])
    many = series.series_fk(M, [[LIM, -LIM], [0.0, 0.0]])
    assert one.shape == (1, 3) and many.shape == (2, 3)
    assert np.allclose(one[0], many[0]) and np.allclose(many[1], [0, 0, 124.0])


# ---------------------------------------------------------------- bug 5: huge targets
@pytest.mark.parametrize("call", ["solve", "solve_dir", "track", "series"])
def test_bug5_huge_targets_are_a_clear_error_without_overflow(call: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="not a physical target"):
            if call == "solve":
                ik.solve_ik(M, [1e200, 0, 0])
            elif call == "solve_dir":
                ik.solve_ik(M, [0, 1e300, 0], direction=[0, 0, 1])
            elif call == "track":
                ik.track_ik(M, [0, 0, -1e250], np.zeros(4))
            else:
                series.ik_series(M, [1e300] * 3)


def test_far_but_physical_targets_and_huge_directions_compute_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = ik.solve_ik(M, [1e5, 0, 0])
        assert not r.reachable and "outside the workspace" in r.reason
        assert np.linalg.norm(r.tool_point) <= seed.reach_bound(M, False) + 1e-9
        ok = ik.solve_ik(M, m.tool_pose(M, np.zeros(4))[:3, 3], direction=[0, 0, 1e300])
        assert ok.reachable and ok.direction_residual_rad <= 1e-9
        assert series.ik_series(M, [1e5, 0, 0]).residual_mm[0] > 0


# ---------------------------------------------------------------- the seed table and the bound
def test_fastkin_matches_the_matrix_model() -> None:
    rng = np.random.default_rng(1)
    A = np.vstack([rng.uniform(-1, 1, (100, 4)) * M.limit, np.zeros(4), [1e-3, -5e-3, 0.02, 1e-12]])
    for swab in (False, True):
        ch = fastkin.chain(M, swab)
        P, Z = fastkin.positions_axes(ch, A)
        for k, a in enumerate(A):
            T = m.tool_pose(M, a, swab)
            Jp, Jz = m.jacobian(M, a, tool=True, swab_held=swab)
            p, z, jp, jz = fastkin.pose_jacobian(ch, a.tolist())
            assert np.allclose(p, T[:3, 3], atol=1e-10) and np.allclose(z, T[:3, 2], atol=1e-12)
            assert np.allclose(np.array(jp).T, Jp, atol=1e-10) and np.allclose(np.array(jz).T, Jz, atol=1e-12)
            assert np.allclose(fastkin.position(ch, a.tolist()), T[:3, 3], atol=1e-10)
            assert np.allclose(P[k], T[:3, 3], atol=1e-10) and np.allclose(Z[k], T[:3, 2], atol=1e-12)


def _near_boundary_configs(n: int, rng: np.random.Generator) -> np.ndarray:
    """Configurations with joints on or within a hair of their limits: the workspace's boundary lives there."""
    A = rng.uniform(-1, 1, (n, 4))
    snap = rng.random((n, 4)) < 0.5
    A[snap] = np.sign(A[snap]) * (1.0 - rng.uniform(0, 1e-3, snap.sum()))
    return A * M.limit


@pytest.mark.parametrize("swab", [False, True])
def test_the_bound_never_rejects_a_reachable_target(swab: bool) -> None:
    tab = seed.table(M, swab)
    rng = np.random.default_rng(5)
    A = np.vstack([rng.uniform(-1, 1, (20000, 4)) * M.limit, _near_boundary_configs(20000, rng)])
    P = m.fk_positions(M, A, swab_held=swab)
    nn = tab.tree.query(P)[0]
    # What the proof promises: every reachable point within the margin of a sample, and inside the ball.
    assert nn.max() <= tab.margin_mm
    assert np.linalg.norm(P, axis=1).max() <= tab.reach_mm
    assert not any(ik._beyond(tab, p, float(d), 0.0) for p, d in zip(P, nn, strict=True))


def test_the_lever_bounds_hold() -> None:
    rho = seed.lever_bounds(M, True)
    rng = np.random.default_rng(2)
    worst = np.zeros(4)
    for a in np.vstack([rng.uniform(-1, 1, (2000, 4)), _near_boundary_configs(500, rng) / M.limit]) * M.limit:
        Jp, _ = m.jacobian(M, a, tool=True, swab_held=True)
        worst = np.maximum(worst, np.linalg.norm(Jp, axis=0))
    assert (worst <= rho).all()


def test_far_targets_are_rejected_by_the_bound_with_the_nearest_point_named() -> None:
    tab = seed.table(M, False)
    for t in ([0.0, 0.0, 400.0], [300.0, 0.0, 0.0], [0.0, -200.0, -250.0]):
        assert ik._outside(tab, np.array(t), 0.01)
        r = ik.solve_ik(M, t)
        assert not r.reachable and "outside the workspace" in r.reason
        assert np.allclose(m.tool_pose(M, r.alpha)[:3, 3], r.tool_point, atol=1e-9)
        assert math.isclose(r.position_residual_mm, float(np.linalg.norm(r.tool_point - t)), rel_tol=1e-9)
    r = ik.solve_ik(M, [0.0, 0.0, 400.0])
    assert np.allclose(r.tool_point, [0, 0, 260], atol=1e-6)  # straight up is the nearest point


def test_nearest_point_is_as_close_as_a_dense_sampling() -> None:
    rng = np.random.default_rng(4)
    A = rng.uniform(-1, 1, (200_000, 4)) * M.limit
    P = m.fk_positions(M, A, swab_held=False)
    outside = 0
    for t in ([0.0, 0.0, 300.0], [250.0, 0.0, 50.0], [0.0, 180.0, 200.0], [-200.0, -200.0, 50.0],
              [0.0, 0.0, -100.0], [120.0, 0.0, 0.0]):  # fmt: skip
        r = ik.solve_ik(M, t)
        brute = float(np.min(np.linalg.norm(P - t, axis=1)))
        assert r.position_residual_mm <= brute + 1e-6
        outside += brute > 1.0 and not r.reachable
    assert outside >= 4


@settings(max_examples=60, deadline=None)
@given(alphas, st.booleans())
def test_cold_start_reaches_fk_targets_including_limit_configurations(alpha: np.ndarray, swab: bool) -> None:
    target = m.tool_pose(M, alpha, swab)[:3, 3]
    r = ik.solve_ik(M, target, swab_held=swab)
    assert r.reachable, r.reason
    assert r.position_residual_mm <= 1e-9


@settings(max_examples=20, deadline=None)
@given(alphas, alphas)
def test_direction_poses_from_a_cold_start(alpha: np.ndarray, alpha0: np.ndarray) -> None:
    T = m.tool_pose(M, alpha)
    for r in (ik.solve_ik(M, T[:3, 3], direction=T[:3, 2]), ik.track_ik(M, T[:3, 3], alpha0, direction=T[:3, 2])):
        if r.reachable:
            assert r.position_residual_mm <= 0.01 and r.direction_residual_rad <= math.radians(1.0)
    r = ik.solve_ik(M, T[:3, 3], direction=T[:3, 2])
    assert r.reachable, r.reason


def test_solutions_are_the_curve_point_nearest_alpha0() -> None:
    # With reg > 0 the result is where the solution curve is locally nearest alpha0: moving along the
    # curve (its null-space direction) does not bring it closer.
    rng = np.random.default_rng(9)
    for a, a0 in zip(rng.uniform(-0.6, 0.6, (10, 4)), rng.uniform(-0.6, 0.6, (10, 4)), strict=True):
        r = ik.solve_ik(M, m.tool_pose(M, a)[:3, 3], alpha0=a0)
        Jp, _ = m.jacobian(M, r.alpha, tool=True)
        n = np.linalg.svd(Jp)[2][-1]
        if (np.abs(r.alpha) < M.limit - 1e-6).all():
            assert abs(n @ (r.alpha - a0)) <= 1e-5 * max(1.0, float(np.linalg.norm(r.alpha - a0)))


def test_seed_table_is_built_once_per_model_parameters() -> None:
    a, b = seed.table(M, False), seed.table(M, False)
    assert a is b
    other = load_model(DEFAULT_CONFIG)
    assert seed.table(other, False) is a  # same parameters, same table
    secs = [msgspec.structs.replace(s, arc_length_mm=45.0) if i == 3 else s for i, s in enumerate(M.robot.sections)]
    shorter = RobotModel.from_robot(msgspec.structs.replace(M.robot, sections=secs))
    assert seed.model_key(shorter, False) != seed.model_key(M, False)
    assert seed.table(shorter, False).reach_mm < a.reach_mm
    t = m.tool_pose(shorter, np.radians([20, -30, 40, 10]))[:3, 3]
    assert ik.solve_ik(shorter, t).reachable


@pytest.mark.parametrize("alpha", [(0.0, 1.0, 0.0, 1.4835298641951802), (0.0, 1.140625, 0.0, 1.4835298641951802)])
def test_a_workspace_corner_is_reached(alpha: tuple[float, ...]) -> None:
    """Hypothesis found these (swab held, the tip section on its 85 deg limit): the distinct seeds stall in local
    minima next to an isolated solution; the near-miss fallback (skipped seeds, then bounded least squares) finds it."""
    target = m.tool_pose(M, np.asarray(alpha), True)[:3, 3]
    r = ik.solve_ik(M, target, swab_held=True)
    assert r.reachable, r.reason
    assert r.position_residual_mm <= 1e-9
