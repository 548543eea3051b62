"""Series unit (sections 1-2): tip position, exact vectorised IK (paper sec. 3.2) and the nearest reachable point."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model import model as m
from services.robot_model.robot import FloatArray, RobotModel

SERIES_REACH_TOL_MM = 1e-6
# Beyond this a target is a caller's bug, and its squares would overflow (same bound as ik.MAX_TARGET_MM).
MAX_TARGET_MM = 1e6


@dataclass(frozen=True)
class SeriesIkResult:
    alpha: FloatArray  # (N,2) rad, sections 1 and 2
    residual_mm: FloatArray  # (N,) distance from the target to the point alpha reaches
    reachable: npt.NDArray[np.bool_]  # (N,)
    nearest: FloatArray  # (N,3) point alpha reaches (the target itself when reachable)


def _monotone_solve(
    f: Callable[[FloatArray], FloatArray],
    df: Callable[[FloatArray], FloatArray],
    target: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
) -> FloatArray:
    """Vectorised safeguarded Newton for increasing f on [lo, hi]; targets outside clamp to an end."""
    a, b = lo.copy(), hi.copy()
    x = np.clip(target / np.maximum(df(np.zeros_like(target)), 1e-12), a, b)
    for _ in range(100):
        fx = f(x) - target
        neg = fx < 0
        a = np.where(neg, x, a)
        b = np.where(neg, b, x)
        step = fx / df(x)
        xn = x - step
        # Newton outside the bracket would diverge near the limits: bisect instead.
        xn = np.where((xn <= a) | (xn >= b) | ~np.isfinite(xn), 0.5 * (a + b), xn)
        done = np.abs(xn - x) <= 2e-16 * np.maximum(1.0, np.abs(x))
        x = xn
        if done.all():
            break
    low, high = target <= f(lo), target >= f(hi)
    return np.where(low, lo, np.where(high, hi, x))


def _sideways(
    S: float, L: float | FloatArray
) -> tuple[Callable[[FloatArray], FloatArray], Callable[[FloatArray], FloatArray]]:
    """x(a) = S g1(a) + L sin(a), the sideways reach of a section bent by a with L beyond it, and dx/da."""
    return (lambda a: S * m.g1(a) + L * np.sin(a)), (lambda a: S * m.dg1(a) + L * np.cos(a))


def _series_check(model: RobotModel) -> None:
    if not (np.isclose(model.theta[0], 0.0) and np.isclose(model.theta[1], np.pi / 2)):
        raise ValueError("series-unit IK assumes the paper's layout: section 1 theta 0, section 2 theta 90 deg")


def series_fk(model: RobotModel, alpha: npt.ArrayLike) -> FloatArray:
    """(N,3) series-unit tip (top of section 2's connector) from (N,2) or (2,) angles, eqs. (10)-(12).

    Angles must be finite and within sections 1-2's limits; anything else is a ValueError naming it.
    """
    raw = np.asarray(alpha, dtype=np.float64)
    if raw.shape != (2,) and (raw.ndim != 2 or raw.shape[1] != 2):
        raise ValueError(f"series angles must have shape (2,) or (N, 2) (sections 1 and 2), got {raw.shape}")
    a = np.atleast_2d(raw)
    lim = model.limit[:2]

    def where(bad: npt.NDArray[np.bool_]) -> tuple[int, int, str]:
        row, col = (int(v) for v in np.argwhere(bad)[0])
        return row, col, f"series angle {f'row {row} ' if a.shape[0] > 1 else ''}section {model.section_names[col]}"

    if not np.isfinite(a).all():
        row, col, name = where(~np.isfinite(a))
        raise ValueError(f"{name} is not finite: {a[row, col]}")
    if (np.abs(a) > lim + m.LIMIT_TOL_RAD).any():
        row, col, name = where(np.abs(a) > lim + m.LIMIT_TOL_RAD)
        deg, lim_deg = np.degrees(a[row, col]), np.degrees(lim[col])
        raise ValueError(f"{name} = {deg:.4f} deg is beyond the limit +/-{lim_deg:.4f} deg")
    return _series_point(model, a[:, 0], a[:, 1])


def _series_point(model: RobotModel, a1: FloatArray, a2: FloatArray) -> FloatArray:
    S1, S2, d1, d2 = model.S[0], model.S[1], model.d[0], model.d[1]
    y = S2 * m.g1(a2) + d2 * np.sin(a2)
    L = d1 + S2 * m.g2(a2) + d2 * np.cos(a2)
    x = S1 * m.g1(a1) + L * np.sin(a1)
    z = S1 * m.g2(a1) + L * np.cos(a1)
    return np.stack([x, y, z], axis=-1)


def _series_jac(model: RobotModel, a1: FloatArray, a2: FloatArray) -> FloatArray:
    S1, S2, d1, d2 = model.S[0], model.S[1], model.d[0], model.d[1]
    L = d1 + S2 * m.g2(a2) + d2 * np.cos(a2)
    dL = S2 * m.dg2(a2) - d2 * np.sin(a2)
    s1, c1 = np.sin(a1), np.cos(a1)
    J = np.zeros((*a1.shape, 3, 2))
    J[..., 0, 0] = S1 * m.dg1(a1) + L * c1
    J[..., 2, 0] = S1 * m.dg2(a1) - L * s1
    J[..., 0, 1] = dL * s1
    J[..., 1, 1] = S2 * m.dg1(a2) + d2 * np.cos(a2)
    J[..., 2, 1] = dL * c1
    return J


def ik_series(model: RobotModel, targets: npt.ArrayLike) -> SeriesIkResult:
    """Exact series-unit IK (paper sec. 3.2) for (N,3) or (3,) tip targets.

    y depends on alpha2 alone (eq. 44) and, with alpha2 fixed, x is strictly increasing in alpha1,
    so two scalar monotone solves give the angles to machine precision; z is then a check.
    Targets off the reachable surface get the nearest point found by a bounded Gauss-Newton.
    """
    _series_check(model)
    t = np.asarray(targets, dtype=np.float64)
    t2 = np.atleast_2d(t)
    if t2.ndim != 2 or t2.shape[1] != 3:
        raise ValueError(f"series targets must have shape (3,) or (N, 3), got {t.shape}")
    if not np.isfinite(t2).all():
        raise ValueError(f"series target row {int(np.argwhere(~np.isfinite(t2))[0, 0])} is not finite")
    if (np.abs(t2) > MAX_TARGET_MM).any():
        row = int(np.argwhere(np.abs(t2) > MAX_TARGET_MM)[0, 0])
        raise ValueError(f"series target row {row} {t2[row].tolist()} mm is beyond +/-{MAX_TARGET_MM:g} mm: "
                         "not a physical target")  # fmt: skip
    S1, S2, d1, d2 = model.S[0], model.S[1], model.d[0], model.d[1]
    lim1, lim2 = np.full(len(t2), model.limit[0]), np.full(len(t2), model.limit[1])
    a2 = _monotone_solve(*_sideways(S2, d2), t2[:, 1], -lim2, lim2)
    L = d1 + S2 * m.g2(a2) + d2 * np.cos(a2)
    a1 = _monotone_solve(*_sideways(S1, L), t2[:, 0], -lim1, lim1)
    p = _series_point(model, a1, a2)
    res = np.linalg.norm(p - t2, axis=1)
    far = res > SERIES_REACH_TOL_MM
    if far.any():
        a1f, a2f, pf = _series_nearest(model, t2[far], a1[far], a2[far])
        a1[far], a2[far], p[far] = a1f, a2f, pf
        res[far] = np.linalg.norm(pf - t2[far], axis=1)
    reachable = res <= SERIES_REACH_TOL_MM
    return SeriesIkResult(np.stack([a1, a2], axis=1), res, reachable, p)


def _series_nearest(
    model: RobotModel, t: FloatArray, a1: FloatArray, a2: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Bounded Newton on |p - t|^2 / 2 from several starts; keeps the closest local minimum.

    Far from the surface Gauss-Newton (J^T J alone) is only linear (the residual times the surface's
    curvature is as large as J^T J), so it stopped short of the minimum: the Hessian here keeps the
    second-order term sum_k r_k d2p_k (central differences of the exact Jacobian), and the loop runs
    until the projected gradient or the step vanishes.
    """
    lim = model.limit[:2]
    grid = np.linspace(-0.8, 0.8, 3)
    starts = [(a1, a2)] + [(np.full_like(a1, u * lim[0]), np.full_like(a2, v * lim[1])) for u in grid for v in grid]
    best_p, best_a1, best_a2 = _series_point(model, a1, a2), a1, a2
    best = np.linalg.norm(best_p - t, axis=1)
    for s1, s2 in starts:
        x = _newton_nearest(model, t, np.stack([s1, s2], axis=1), lim)
        d = np.linalg.norm(_series_point(model, x[:, 0], x[:, 1]) - t, axis=1)
        better = d < best
        best = np.where(better, d, best)
        best_a1 = np.where(better, x[:, 0], best_a1)
        best_a2 = np.where(better, x[:, 1], best_a2)
    return best_a1, best_a2, _series_point(model, best_a1, best_a2)


def _newton_nearest(model: RobotModel, t: FloatArray, x: FloatArray, lim: FloatArray, iters: int = 100) -> FloatArray:
    """(N,2) local minimisers of |p(x) - t|^2 in the box, damped Newton with a projected active set."""
    h = 1e-6
    eye = np.eye(2)
    mu = np.full(len(t), 1e-6)
    r = _series_point(model, x[:, 0], x[:, 1]) - t
    cost = (r * r).sum(axis=1)
    done = np.zeros(len(t), dtype=bool)
    for _ in range(iters):
        J = _series_jac(model, x[:, 0], x[:, 1])  # (N,3,2)
        g = np.einsum("nki,nk->ni", J, r)
        # Second-order term: d/dx_j of J[:, :, i] by central differences of the exact Jacobian.
        D = np.stack([(_series_jac(model, x[:, 0] + h * e[0], x[:, 1] + h * e[1])
                       - _series_jac(model, x[:, 0] - h * e[0], x[:, 1] - h * e[1])) / (2 * h) for e in eye],
                     axis=-1)  # (N,3,2,2) fmt: skip
        H = np.einsum("nki,nkj->nij", J, J) + np.einsum("nk,nkij->nij", r, D)
        H = 0.5 * (H + np.swapaxes(H, 1, 2))
        # A joint on its bound whose gradient points outward stays there.
        pinned = ((x >= lim) & (g < 0)) | ((x <= -lim) & (g > 0))
        gp = np.where(pinned, 0.0, g)
        keep = ~pinned
        Hp = H * (keep[:, :, None] & keep[:, None, :]) + eye * pinned[:, :, None]
        scale = np.maximum(np.abs(Hp).max(axis=(1, 2)), 1e-12)
        A = Hp + (mu * scale)[:, None, None] * eye
        # Indefinite H (a saddle, or far out on a concave stretch): damp until positive definite.
        det, tr = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] ** 2, A[:, 0, 0] + A[:, 1, 1]
        bad = (det <= 0) | (tr <= 0)
        A = np.where(bad[:, None, None], A + (np.abs(np.linalg.eigvalsh(A)).max(axis=1) * 2)[:, None, None] * eye, A)
        step = -np.linalg.solve(A, gp[..., None])[..., 0]
        xn = np.clip(x + step, -lim, lim)
        rn = _series_point(model, xn[:, 0], xn[:, 1]) - t
        cn = (rn * rn).sum(axis=1)
        ok = (cn <= cost) & ~done
        moved = np.abs(xn - x).max(axis=1)
        x = np.where(ok[:, None], xn, x)
        r = np.where(ok[:, None], rn, r)
        flat = np.abs(gp).max(axis=1) <= 1e-13 * (1.0 + np.sqrt(cost))
        done |= (ok & ((moved < 1e-14) | (cost - cn <= 1e-16 * cost))) | flat
        cost = np.where(ok, cn, cost)
        mu = np.where(ok, np.maximum(mu * 0.1, 1e-12), mu * 10.0)
        done |= mu > 1e8
        if done.all():
            break
    return x
