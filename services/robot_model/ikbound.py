"""A proven lower bound on a target's distance to the workspace: branch and bound over the seed grid's cells."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model.fastkin import Chain
from services.robot_model.robot import N_SECTIONS, FloatArray

# Budgets. Giving up only means "not proven": solve_ik's tries decide as before. A reachable target's cells
# never all prune, so the budgets are what such a target pays when its first start failed.
MAX_CELLS = 2500  # child cells evaluated (2^SPLIT per split cell)
MAX_ROWS = 1200  # grid cells within reach of t beyond which it is most likely reachable (not worth the cost)
MAX_BASE = 200  # more grid cells than this survive the first test: the target is most likely reachable
LEVELS = 6  # refinements of a surviving grid cell
SPLIT = 2  # joints halved per refinement: the two that widen the cell's bound most
GIVE_UP_FRAC = 0.5  # a cell center this much closer than where the solver stalled: not worth proving
# Slack for the float32 Jacobians stored per node (relative 6e-8 of at most 410 mm/rad: < 3e-5 mm) and rounding.
SLACK_MM = 1e-3
_SIGNS = np.array(np.meshgrid(*[[-1.0, 1.0]] * SPLIT, indexing="ij")).reshape(SPLIT, -1).T  # (2^SPLIT, SPLIT)
_BLOCK = 4096  # rows per block when building the cells
_MAXIDX = np.maximum.outer(np.arange(N_SECTIONS), np.arange(N_SECTIONS))


@dataclass(frozen=True, eq=False)
class Cells:
    """Per grid node: its half-cell (clipped at the limits) and Jacobian, and the second-derivative bounds."""

    n: int  # the grid is the first n rows of the seed table
    half: FloatArray  # (4,) half the grid spacing per joint (rad)
    lim: FloatArray  # (4,)
    jac: npt.NDArray[np.float32]  # (n,4,3) dp/da_i at the node
    reach: npt.NDArray[np.float32]  # (n,) no point of the node's cell is farther than this from its tool point
    radius_mm: float  # the largest reach: a cell whose tool point is farther from t cannot reach it
    L: FloatArray  # (4,4) sup |d2p/da_i da_j| over the whole box


def second_bounds(S: FloatArray, d: FloatArray, tool_mm: float) -> tuple[FloatArray, FloatArray]:
    """rho_i >= |dp/da_i| (seed.lever_bounds) and L_ij >= |d2p/da_i da_j|, for every configuration.

    In section i's base frame p = t_i(a_i) + R_i(a_i) q_i (q_i: the tool point from section i's end).
    For i < j, d2p/da_i da_j = k_i x (R_i dq_i/da_j), no longer than |dp/da_j| <= rho_j (seed.lever_bounds:
    S_j/2 + d_j + the path length above j). For i = j, t_i'' = S int_0^1 s^2 (-sin as, -cos as) ds -
    d (sin a, cos a) is at most S/3 + d long and |k_i x (k_i x R_i q_i)| <= |q_i| <= the path above i.
    """
    seg = S + d
    above = np.array([seg[i + 1 :].sum() for i in range(N_SECTIONS)]) + tool_mm
    rho = S / 2.0 + d + above
    L = rho[_MAXIDX].astype(np.float64)
    L[np.diag_indices(N_SECTIONS)] = S / 3.0 + d + above
    return np.asarray(rho, dtype=np.float64), np.asarray(L, dtype=np.float64)


def pose_jacobians(ch: Chain, A: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(N,4) angles -> tool points (N,3) and Jacobians (N,4,3): fastkin.pose_jacobian's sweep on columns.

    V[:, 0] is the tool point, V[:, 1 + k] the column of section 3 - k, all carried into each section's
    base frame by the same rotation.
    """
    n = A.shape[0]
    At = A.T
    C, Sn = np.cos(At), np.sin(At)
    if np.abs(At).min() < 1e-2:  # the closed forms cancel near 0; Taylor series are exact to rounding there
        a2 = At * At
        small = np.abs(At) < 1e-2
        sa = np.where(small, 1.0, At)
        g1 = np.where(small, At * (0.5 - a2 / 24.0 + a2 * a2 / 720.0), (1.0 - C) / sa)
        g2 = np.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, Sn / sa)
        dg1 = np.where(small, 0.5 - a2 / 8.0 + a2 * a2 / 144.0, (sa * Sn - (1.0 - C)) / (sa * sa))
        dg2 = np.where(small, At * (-1.0 / 3.0 + a2 / 30.0 - a2 * a2 / 840.0), (sa * C - Sn) / (sa * sa))
    else:
        inv = 1.0 / At
        g1, g2 = (1.0 - C) * inv, Sn * inv
        dg1, dg2 = (Sn - g1) * inv, (C - g2) * inv
    Sv, dv = np.array(ch.S)[:, None], np.array(ch.d)[:, None]
    U, W = Sv * g1 + dv * Sn, Sv * g2 + dv * C
    dU, dW = Sv * dg1 + dv * C, Sv * dg2 - dv * Sn
    V = np.zeros((3, N_SECTIONS + 1, n))
    V[2, 0] = ch.tool_mm
    for k, i in enumerate(range(N_SECTIONS - 1, -1, -1)):
        ct, st, c, s = ch.ct[i], ch.st[i], C[i], Sn[i]
        X = V[:, : k + 1]
        h = ct * X[0] + st * X[1]
        dh = c * h + s * X[2] - h
        X[0] += ct * dh
        X[1] += st * dh
        X[2] = -s * h + c * X[2]
        # k_i x (R_i q_i) + dt_i/da: the new column, from the tool point before this section's offset.
        rz = X[2, 0] + dU[i]
        V[0, k + 1] = ct * rz
        V[1, k + 1] = st * rz
        V[2, k + 1] = dW[i] - (ct * X[0, 0] + st * X[1, 0])
        X[0, 0] += ct * U[i]
        X[1, 0] += st * U[i]
        X[2, 0] += W[i]
    return V[:, 0].T, V[:, N_SECTIONS:0:-1].transpose(2, 1, 0)


def cells(ch: Chain, grid: FloatArray, half: FloatArray) -> Cells:
    """The per-node data of the grid (the first rows of a seed table); about 2.9 MB for 55k nodes.

    Built in blocks: whole-grid temporaries (tens of MB) would stay in the process's heap after use.
    """
    rho, L = second_bounds(np.array(ch.S), np.array(ch.d), ch.tool_mm)
    lim = np.array(ch.lim)
    jac = np.empty((len(grid), N_SECTIONS, 3), dtype=np.float32)
    reach = np.empty(len(grid), dtype=np.float32)
    for k in range(0, len(grid), _BLOCK):
        rows = grid[k : k + _BLOCK]
        _, J = pose_jacobians(ch, rows)
        lo, hi = _halves(rows, lim, half)
        m = np.maximum(-lo, hi)
        # Per cell, the isotropic version of _lower's bound, |p - p(c)| <= sum |J_i| m_i + |R|, or the mean
        # value theorem's sum rho_i m_i (the seed table's margin) when that is smaller.
        cols = np.sqrt(np.einsum("nij,nij->ni", J, J))
        r = np.minimum(np.einsum("ni,ni->n", cols, m) + 0.5 * np.einsum("ni,ij,nj->n", m, L, m), m @ rho)
        jac[k : k + _BLOCK] = J
        reach[k : k + _BLOCK] = r * (1.0 + 1e-6) + SLACK_MM
    return Cells(n=len(grid), half=np.asarray(half, dtype=np.float64), lim=lim, jac=jac, reach=reach,
                 radius_mm=float(reach.max()) * (1.0 + 1e-6), L=L)  # fmt: skip


def _halves(a: FloatArray, lim: FloatArray, half: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A node's cell relative to it: half a spacing each way, one-sided on a limit."""
    return np.where(a <= -lim, 0.0, -half), np.where(a >= lim, 0.0, half)


def _lower(c: Cells, t: FloatArray, u: FloatArray | None, P: FloatArray, J: npt.NDArray[np.floating],
           lo: FloatArray, hi: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:  # fmt: skip
    """Lower bounds on |t - p(a)| over the cells center + [lo, hi] (per joint), the center distances, and
    what each joint's width costs the bound (where to split).

    Taylor at the center: p = p(c) + J(c) e + R, |R| <= 1/2 sum_ij L_ij |e_i| |e_j|, so for a unit n:
    |t - p| >= n.(t - p(c)) - max_e (n.J(c)) e - |R|, with n = (t - p(c)) / |t - p(c)| per cell and,
    when given, u for all. The linear term is exact over the cell, so a cell on a limit (one-sided) whose
    joint pushes outward costs nothing there: the workspace boundary's first-order condition.
    """
    r = t - P
    dist = np.sqrt(np.einsum("ni,ni->n", r, r))
    nrm = r / np.maximum(dist, 1e-300)[:, None]
    g = np.einsum("nij,nj->ni", J, nrm)
    m = np.maximum(-lo, hi)
    lin = np.maximum(g * lo, g * hi).sum(axis=1)
    remj = 0.5 * m * (m @ c.L)
    rem = remj.sum(axis=1)
    lb = dist - lin - rem
    contrib = np.abs(g) * m + remj  # what each joint's width costs the bound
    if u is not None:
        # The same bound along one direction for all cells (the outward normal where a solver stalled):
        # near the nearest point the per-cell direction turns with the cell, this one does not.
        gu = J @ u
        lbu = r @ u - np.maximum(gu * lo, gu * hi).sum(axis=1) - rem
        better = lbu > lb
        lb = np.where(better, lbu, lb)
        contrib = np.where(better[:, None], np.abs(gu) * m + remj, contrib)
    return lb - SLACK_MM, dist, contrib


def unreachable(c: Cells, ch: Chain, alpha: FloatArray, points: FloatArray, near: npt.NDArray[np.int64],
                t: FloatArray, tol: float, u: FloatArray | None = None,
                stalled_mm: float = math.inf) -> tuple[bool, FloatArray | None]:  # fmt: skip
    """(True, None) only if no configuration reaches within tol of t (a proof); else (False, a cell center
    whose tool point is the closest seen, when one is closer than stalled_mm: a seed for the solver).

    `near`: the seed-table rows within radius_mm (+ tol) of t (no other cell can reach it). Each grid
    cell is bounded by its reach, then by _lower; the cells that do not prune are halved on the SPLIT
    joints that widen their bounds most, up to LEVELS times. It gives up early (not proven) when a
    cell center comes closer than GIVE_UP_FRAC * stalled_mm (where a solve stalled: the workspace goes
    on past that local minimum toward t, the sign of a reachable target), or when cells stop dwindling.
    """
    idx = near[near < c.n]
    if len(idx) == 0:
        return True, None
    d = points[idx] - t
    close = np.einsum("ni,ni->n", d, d) <= (c.reach[idx].astype(np.float64) + tol) ** 2
    idx = idx[close]
    if len(idx) == 0:
        return True, None
    if len(idx) > MAX_ROWS:
        return False, None
    a = alpha[idx]
    lo, hi = _halves(a, c.lim, c.half)
    lb, dist, contrib = _lower(c, t, u, points[idx], c.jac[idx], lo, hi)
    keep = lb <= tol
    kept = int(keep.sum())
    if kept == 0:
        return True, None
    if kept > MAX_BASE:
        return False, None
    ctr = a[keep] + (lo[keep] + hi[keep]) / 2.0
    w = (hi[keep] - lo[keep]) / 2.0
    contrib = contrib[keep]
    spent, was, quit_mm = 0, kept, GIVE_UP_FRAC * stalled_mm
    for _ in range(LEVELS):
        # Halve every cell on the SPLIT joints that widen the surviving cells' bounds most (2^SPLIT children).
        top = np.argsort(-contrib.sum(axis=0))[:SPLIT]
        off = np.zeros((len(_SIGNS), N_SECTIONS))
        off[:, top] = _SIGNS
        scale = np.ones(N_SECTIONS)
        scale[top] = 0.5
        ctr = (ctr[:, None, :] + off[None] * (0.5 * w)[:, None, :]).reshape(-1, N_SECTIONS)
        w = np.repeat(w * scale, len(_SIGNS), axis=0)
        spent += len(ctr)
        if spent > MAX_CELLS:
            return False, None
        P, J = pose_jacobians(ch, ctr)
        lb, dist, contrib = _lower(c, t, u, P, J, -w, w)
        best = int(np.argmin(dist))
        if dist[best] <= max(tol, quit_mm):
            return False, ctr[best]
        keep = lb <= tol
        kept = int(keep.sum())
        if kept == 0:
            return True, None
        if kept > was:
            # More cells survive than before the split: they follow a piece of the workspace that comes
            # within tol of t (a reachable target's solution curve); outside, the survivors dwindle.
            return False, ctr[best]
        ctr, w, contrib, was = ctr[keep], w[keep], contrib[keep], kept
    return False, None
