"""solve_ik's input checks and its slow but sure last resort (scipy's bounded trust-region least squares)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from services.robot_model.fastkin import Chain, Vec3, pose_jacobian, position
from services.robot_model.robot import FloatArray

# No physical target is a kilometre away; beyond this a target is a caller's bug (and would overflow).
MAX_TARGET_MM = 1e6


def check_vec3(v: npt.ArrayLike, name: str) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} is not finite: {a.tolist()}")
    return a


def check_target(v: npt.ArrayLike) -> FloatArray:
    t = check_vec3(v, "target")
    big = float(np.abs(t).max())
    if big > MAX_TARGET_MM:
        raise ValueError(f"target {t.tolist()} mm is beyond +/-{MAX_TARGET_MM:g} mm on an axis: not a physical target")
    return t


def check_direction(direction: npt.ArrayLike | None) -> FloatArray | None:
    if direction is None:
        return None
    u = check_vec3(direction, "direction")
    big = float(np.abs(u).max())
    if big < 1e-9:
        raise ValueError("direction must be a nonzero vector (the tool z axis to approach along)")
    u = u / big  # scaled first so that huge components cannot overflow the norm
    return u / float(np.linalg.norm(u))


def bounded(ch: Chain, start: list[float], t: Vec3) -> tuple[float, list[float], Vec3]:
    """scipy's bounded trust-region least squares on the position residual, from `start`."""
    def fun(a: FloatArray) -> FloatArray:
        return np.subtract(position(ch, a.tolist()), t)

    def jac(a: FloatArray) -> FloatArray:
        return np.array(pose_jacobian(ch, a.tolist())[2]).T

    lim = np.asarray(ch.lim)
    x0 = np.clip(start, -lim, lim)
    sol = least_squares(fun, x0, jac=jac, bounds=(-lim, lim), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        max_nfev=100)
    x = [float(v) for v in np.clip(sol.x, -lim, lim)]
    p = position(ch, x)
    return math.dist(p, t), x, p
