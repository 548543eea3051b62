"""Inverse kinematics of the full robot: bounded least squares with seeds, and path-following Newton."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from services.robot_model import model as m
from services.robot_model.robot import N_SECTIONS, FloatArray, RobotModel


@dataclass(frozen=True)
class IkResult:
    alpha: FloatArray  # (4,) rad; the best configuration found even when unreachable
    cable_lengths: FloatArray  # (8,) mm for alpha
    position_residual_mm: float
    direction_residual_rad: float  # 0 when no direction was requested
    reachable: bool
    tool_point: FloatArray  # (3,) tool point alpha reaches: the nearest reachable one if not reachable
    reason: str  # "ok" or why the target is not reachable


def _check_vec3(v: npt.ArrayLike, name: str) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} is not finite: {a.tolist()}")
    return a


def _check_direction(direction: npt.ArrayLike | None) -> FloatArray | None:
    if direction is None:
        return None
    u = _check_vec3(direction, "direction")
    n = float(np.linalg.norm(u))
    if n < 1e-9:
        raise ValueError("direction must be a nonzero vector (the tool z axis to approach along)")
    return u / n


def _errors(
    model: RobotModel, alpha: FloatArray, target: FloatArray, u: FloatArray | None, swab: bool
) -> tuple[FloatArray, float, float]:
    T = m.tool_pose(model, alpha, swab)
    pos = float(np.linalg.norm(T[:3, 3] - target))
    ang = 0.0 if u is None else float(np.arctan2(np.linalg.norm(np.cross(T[:3, 2], u)), T[:3, 2] @ u))
    return T[:3, 3], pos, ang


def _lsq(
    model: RobotModel,
    x0: FloatArray,
    target: FloatArray,
    u: FloatArray | None,
    swab: bool,
    w: float,
    reg: float,
    ref: FloatArray,
    tight: bool,
) -> FloatArray:
    """One bounded least_squares solve of [pos, w*(z - u), sqrt(reg)*(alpha - ref)]."""
    lim = model.limit
    sq = math.sqrt(reg)

    def fun(a: FloatArray) -> FloatArray:
        T = m.tool_pose(model, a, swab)
        parts = [T[:3, 3] - target]
        if u is not None:
            parts.append(w * (T[:3, 2] - u))
        if reg > 0:
            parts.append(sq * (a - ref))
        return np.concatenate(parts)

    def jac(a: FloatArray) -> FloatArray:
        Jp, Jz = m.jacobian(model, a, tool=True, swab_held=swab)
        parts = [Jp]
        if u is not None:
            parts.append(w * Jz)
        if reg > 0:
            parts.append(sq * np.eye(N_SECTIONS))
        return np.vstack(parts)

    # The tight solve only has to get Newton's basin (see _polish): cap its work.
    tol, nfev = (1e-15, 40) if tight else (1e-8, 200)
    x0 = np.clip(x0, -lim * (1 - 1e-12), lim * (1 - 1e-12))
    # trf divides by a zero step norm once the residual is exactly zero; that is harmless.
    with np.errstate(invalid="ignore", divide="ignore"):
        sol = least_squares(
            fun, x0, jac=jac, bounds=(-lim, lim), method="trf", xtol=tol, ftol=tol, gtol=tol, max_nfev=nfev
        )
    return np.clip(np.asarray(sol.x, dtype=np.float64), -lim, lim)


def _polish(model: RobotModel, a: FloatArray, target: FloatArray, swab: bool) -> FloatArray:
    """Minimum-norm Newton steps on position only; joints that would cross a limit are pinned there.

    least_squares converges slowly to 1e-9 mm on this redundant (rank-3, 4-unknown) problem,
    while Newton is quadratic once it is close.
    """
    lim = model.limit
    free = np.abs(a) < lim
    x = a.copy()
    best, best_r = a.copy(), float(np.linalg.norm(m.tool_pose(model, a, swab)[:3, 3] - target))
    # At workspace-boundary targets the Jacobian is singular and Newton is only linear (error /4 per
    # step), hence the generous iteration count; each step is cheap.
    for _ in range(40):
        if best_r < 1e-12 or not free.any():
            break
        Jp, _ = m.jacobian(model, x, tool=True, swab_held=swab)
        r = m.tool_pose(model, x, swab)[:3, 3] - target
        x = x.copy()
        x[free] -= np.linalg.lstsq(Jp[:, free], r, rcond=None)[0]
        free &= np.abs(x) < lim
        x = np.clip(x, -lim, lim)
        rn = float(np.linalg.norm(m.tool_pose(model, x, swab)[:3, 3] - target))
        if rn < best_r:
            best, best_r = x, rn
    return best


_SEEDS = np.array(
    [[0, 0, 0, 0], [0.6, 0.6, 0.6, 0.6], [-0.6, -0.6, -0.6, -0.6], [0.6, -0.6, 0.6, -0.6],
     [-0.6, 0.6, -0.6, 0.6], [1.2, 0, -1.2, 0], [0, 1.2, 0, -1.2], [-1.2, 0, 1.2, 0], [0, -1.2, 0, 1.2]],
    dtype=np.float64,
)  # fmt: skip


def solve_ik(
    model: RobotModel,
    target: npt.ArrayLike,
    *,
    alpha0: npt.ArrayLike | None = None,
    direction: npt.ArrayLike | None = None,
    swab_held: bool = False,
    pos_tol_mm: float = 0.01,
    dir_tol_rad: float = math.radians(1.0),
    dir_weight_mm: float = 50.0,
    reg: float = 1e-2,
) -> IkResult:
    """Tool-point IK with optional approach direction (tool z axis), continuing from alpha0.

    4 angles against 3 position (+2 direction) equations: without a direction the solutions form a
    curve and the first solve adds reg*|alpha - alpha0|^2 (mm^2/rad^2) to pick the point of that
    curve nearest alpha0; a second solve drops it so the position is exact. With a direction the
    system is over-determined: the solution minimises |pos err|^2 + (dir_weight_mm*|z - u|)^2, i.e.
    1 deg of direction error costs as much as dir_weight_mm*pi/180 mm of position error.
    """
    t = _check_vec3(target, "target")
    u = _check_direction(direction)
    a0 = np.zeros(N_SECTIONS) if alpha0 is None else m.check_alpha(model, alpha0, "alpha0")
    for name, val in (
        ("pos_tol_mm", pos_tol_mm),
        ("dir_tol_rad", dir_tol_rad),
        ("dir_weight_mm", dir_weight_mm),
    ):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be positive and finite, got {val}")
    if not (math.isfinite(reg) and reg >= 0):
        raise ValueError(f"reg must be >= 0 and finite, got {reg}")

    def attempt(start: FloatArray) -> tuple[FloatArray, FloatArray, float, float]:
        a = _lsq(model, start, t, u, swab_held, dir_weight_mm, reg, a0, tight=False)
        if u is None:
            # Unregularised refinement: Newton first (quadratic, cheap); the tight least_squares
            # solve only when Newton cannot finish (limits, singular boundary points).
            a = _polish(model, a, t, swab_held)
            if _errors(model, a, t, u, swab_held)[1] > 1e-10:
                a = _polish(model, _lsq(model, a, t, u, swab_held, dir_weight_mm, 0.0, a0, tight=True), t, swab_held)
        else:
            a = _lsq(model, a, t, u, swab_held, dir_weight_mm, 0.0, a0, tight=True)
        p, pe, de = _errors(model, a, t, u, swab_held)
        return a, p, pe, de

    def score(pe: float, de: float) -> float:
        return pe * pe + (dir_weight_mm * de) ** 2

    best = attempt(a0)
    if best[2] > pos_tol_mm or best[3] > dir_tol_rad:
        # The branch next to alpha0 failed: search others before calling the target unreachable.
        for seed in _SEEDS * model.limit / np.radians(85.0):
            cand = attempt(seed)
            if score(cand[2], cand[3]) < score(best[2], best[3]):
                best = cand
            if best[2] <= pos_tol_mm and best[3] <= dir_tol_rad:
                break
    a, p, pe, de = best
    return _result(model, a, p, pe, de, pos_tol_mm, dir_tol_rad)


def _result(
    model: RobotModel, a: FloatArray, p: FloatArray, pe: float, de: float, pos_tol: float, dir_tol: float
) -> IkResult:
    reachable = pe <= pos_tol and de <= dir_tol
    if reachable:
        reason = "ok"
    elif pe > pos_tol:
        reason = (
            f"target outside the workspace: position residual {pe:.4g} mm > {pos_tol} mm; "
            f"nearest reachable tool point {np.round(p, 3).tolist()}"
        )
    else:
        reason = (
            f"approach direction not achievable at this point: direction residual "
            f"{math.degrees(de):.3f} deg > {math.degrees(dir_tol):.3f} deg"
        )
    return IkResult(a, m.cable_lengths(model, a), pe, de, reachable, p, reason)


def _constrained_newton(
    model: RobotModel, a: FloatArray, t: FloatArray, u: FloatArray | None, swab: bool, iters: int = 30
) -> FloatArray | None:
    """Newton on position; with a direction, also turn the tool axis toward u inside the redundancy.

    Each step solves min |Jz d + (z - u)|^2 subject to Jp d = -(p - t) (KKT system), so the position
    constraint is met exactly while the spare degree of freedom serves the direction.
    Returns None if a step would leave the joint limits (caller falls back to the global solver).
    """
    lim = model.limit
    for _ in range(iters):
        T = m.tool_pose(model, a, swab)
        Jp, Jz = m.jacobian(model, a, tool=True, swab_held=swab)
        rp = T[:3, 3] - t
        if u is None:
            step = -np.linalg.lstsq(Jp, rp, rcond=None)[0]
        else:
            K = np.zeros((7, 7))
            K[:4, :4] = Jz.T @ Jz + 1e-9 * np.eye(4)
            K[:4, 4:], K[4:, :4] = Jp.T, Jp
            rhs = np.concatenate([-Jz.T @ (T[:3, 2] - u), -rp])
            step = np.linalg.lstsq(K, rhs, rcond=None)[0][:4]
        big = float(np.abs(step).max())
        if big > 0.2:  # keep steps local: a long step would hop to another branch
            step *= 0.2 / big
        an = a + step
        if np.any(np.abs(an) > lim):
            return None
        a = an
        if big < 1e-11:
            break
    return a


def track_ik(
    model: RobotModel,
    target: npt.ArrayLike,
    alpha_prev: npt.ArrayLike,
    *,
    direction: npt.ArrayLike | None = None,
    swab_held: bool = False,
    pos_tol_mm: float = 0.01,
    dir_tol_rad: float = math.radians(1.0),
) -> IkResult:
    """IK for a target close to alpha_prev (path following), continuous along a path.

    Position is a hard constraint; a direction is served by the spare degree of freedom as well as
    it can be (see _constrained_newton) and must end within dir_tol_rad to count as reachable.
    Falls back to solve_ik (position only, from alpha_prev) when the local Newton fails.
    """
    t = _check_vec3(target, "target")
    u = _check_direction(direction)
    a0 = m.check_alpha(model, alpha_prev, "alpha_prev")
    a = _constrained_newton(model, a0.copy(), t, u, swab_held)
    if a is None or _errors(model, a, t, u, swab_held)[1] > min(pos_tol_mm, 1e-6):
        base = solve_ik(model, t, alpha0=a0, swab_held=swab_held, pos_tol_mm=pos_tol_mm)
        a = base.alpha
        if base.reachable and u is not None:
            turned = _constrained_newton(model, a, t, u, swab_held)
            a = base.alpha if turned is None else turned
    p, pe, de = _errors(model, a, t, u, swab_held)
    return _result(model, a, p, pe, de, pos_tol_mm, dir_tol_rad)
