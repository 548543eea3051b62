"""The cell bound (services/robot_model/ikbound.py): its constants hold, it never proves a reachable target, it
proves targets just outside the workspace, and solve_ik's answers stay right with it."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot_model import fastkin, ik, ikbound, seed
from services.robot_model import model as m
from services.robot_model.robot import DEFAULT_CONFIG, load_model

M = load_model(DEFAULT_CONFIG)


def _limit_heavy(n: int, rng: np.random.Generator) -> np.ndarray:
    """Half the joints on, 1e-6 or 1e-3 inside their limits: where the workspace boundary and the hard targets are."""
    A = rng.uniform(-1, 1, (n, 4))
    snap = rng.random((n, 4)) < 0.5
    A[snap] = np.sign(A[snap]) * (1.0 - rng.choice([0.0, 1e-6, 1e-3], snap.sum()))
    return A * M.limit


def _prove(tab: seed.SeedTable, t: np.ndarray, tol: float = 0.01, stalled: np.ndarray | None = None) -> bool:
    return ik._proven_out(tab, t, tol, t if stalled is None else stalled)[0]


def test_vectorised_pose_jacobians_match_the_scalar_sweep() -> None:
    rng = np.random.default_rng(3)
    A = np.vstack([rng.uniform(-1, 1, (60, 4)) * M.limit, np.zeros(4), [1e-5, -5e-3, 0.02, 1e-12], M.limit])
    for swab in (False, True):
        ch = fastkin.chain(M, swab)
        for rows in (A, A[:50]):  # with and without angles near 0 (the series branch)
            P, J = ikbound.pose_jacobians(ch, rows)
            for k, a in enumerate(rows):
                p, _, jp, _ = fastkin.pose_jacobian(ch, a.tolist())
                assert np.allclose(P[k], p, atol=1e-10) and np.allclose(J[k], np.array(jp), atol=1e-10)


@pytest.mark.parametrize("swab", [False, True])
def test_second_derivative_bounds_hold(swab: bool) -> None:
    ch = fastkin.chain(M, swab)
    rho, L = ikbound.second_bounds(np.array(ch.S), np.array(ch.d), ch.tool_mm)
    assert np.allclose(rho, seed.lever_bounds(M, swab))
    rng = np.random.default_rng(8)
    A = np.vstack([rng.uniform(-1, 1, (1500, 4)) * M.limit, _limit_heavy(500, rng)])
    h = 1e-5
    worst = np.zeros((4, 4))
    for j in range(4):
        up, dn = A.copy(), A.copy()
        up[:, j] += h
        dn[:, j] -= h
        d2 = (ikbound.pose_jacobians(ch, up)[1] - ikbound.pose_jacobians(ch, dn)[1]) / (2 * h)  # d/da_j of dp/da_i
        worst[:, j] = np.linalg.norm(d2, axis=2).max(axis=0)
    assert (worst <= L * (1 + 1e-6) + 1e-6).all(), (worst, L)
    assert (worst.max(axis=0) >= 0.5 * L.max(axis=0)).all()  # and not absurdly loose


@pytest.mark.parametrize("swab", [False, True])
def test_the_cell_bound_never_proves_a_reachable_target(swab: bool) -> None:
    tab = seed.table(M, swab)
    rng = np.random.default_rng(31 + swab)
    A = np.vstack([_limit_heavy(400, rng), rng.uniform(-1, 1, (200, 4)) * M.limit])
    P = m.fk_positions(M, A, swab_held=swab)
    for p in P:
        assert not _prove(tab, p, 0.01)
        # also asked with a "stalled" point a few mm off, as solve_ik does
        off = rng.normal(size=3)
        assert not _prove(tab, p, 0.01, p + 3.0 * off / np.linalg.norm(off))


def test_cells_cover_the_joint_box_and_their_reach_bounds_hold() -> None:
    tab = seed.table(M, False)
    c = tab.cells
    rng = np.random.default_rng(4)
    A = np.vstack([rng.uniform(-1, 1, (3000, 4)) * M.limit, _limit_heavy(1000, rng)])
    grid_axes = [np.unique(tab.alpha[: c.n, j]) for j in range(4)]
    node = np.stack([grid_axes[j][np.abs(A[:, j, None] - grid_axes[j][None]).argmin(axis=1)] for j in range(4)], axis=1)
    assert (np.abs(A - node) <= c.half * (1 + 1e-12)).all()  # every configuration is in its nearest node's cell
    index = {tuple(a): k for k, a in enumerate(tab.alpha[: c.n])}
    rows = np.array([index[tuple(a)] for a in node])
    P = m.fk_positions(M, A, swab_held=False)
    assert (np.linalg.norm(P - tab.points[rows], axis=1) <= c.reach[rows]).all()
    assert c.radius_mm <= tab.margin_mm + 2 * ikbound.SLACK_MM  # never wider than the coarse bound


def _outside_support(tab: seed.SeedTable, d: np.ndarray, beyond_mm: float) -> np.ndarray:
    """A point beyond_mm past the workspace's support plane in direction d (found by LM from the best samples)."""
    best, p_best = -np.inf, None
    for i in np.argsort(tab.points @ d)[-20:]:
        x = tab.alpha[i].tolist()
        for _ in range(60):  # projected gradient ascent of d.p with a shrinking step: crude but enough
            p, _, J, _ = fastkin.pose_jacobian(tab.chain, x)
            g = np.array(J) @ d
            x = np.clip(np.array(x) + 2e-4 * g, -M.limit, M.limit).tolist()
        p = np.array(fastkin.position(tab.chain, x))
        if p @ d > best:
            best, p_best = float(p @ d), p
    assert p_best is not None
    return p_best + d * beyond_mm


def test_targets_just_outside_are_proven_and_rejected_with_the_nearest_point() -> None:
    tab = seed.table(M, False)
    rng = np.random.default_rng(12)
    proven = 0
    for _ in range(12):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        t = _outside_support(tab, d, 3.0)  # at least 3 mm out (more where the ascent stopped short)
        if ik._outside(tab, t, 0.01):
            continue  # the coarse bound already proves it
        proven += _prove(tab, t, 0.01, t - 3.0 * d)
        r = ik.solve_ik(M, t)
        assert not r.reachable and "outside the workspace" in r.reason and "nearest reachable tool point" in r.reason
        assert np.allclose(m.tool_pose(M, r.alpha)[:3, 3], r.tool_point, atol=1e-9)
    assert proven >= 6


@pytest.mark.parametrize("swab", [False, True])
def test_limit_heavy_reachable_targets_are_still_reached(swab: bool) -> None:
    rng = np.random.default_rng(77 + swab)
    A = _limit_heavy(600, rng)
    P = m.fk_positions(M, A, swab_held=swab)
    for a, p in zip(A, P, strict=True):
        r = ik.solve_ik(M, p, swab_held=swab)
        assert r.reachable, (a.tolist(), r.reason)
        assert r.position_residual_mm <= 1e-9
