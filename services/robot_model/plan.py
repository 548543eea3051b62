"""Motion planning: trapezoidal-profile joint and Cartesian straight-line setpoints, every waypoint checked."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model import ik
from services.robot_model import model as m
from services.robot_model.profile import fastest
from services.robot_model.robot import N_SECTIONS, FloatArray, RobotModel

MAX_SETPOINTS = 20000
# A larger step between consecutive IK solutions means the solver changed branch mid-path.
MAX_JOINT_STEP_RAD = math.radians(5.0)
# Pure re-orientation has no path length: count each radian of tool-axis turn as this many mm.
REORIENT_MM_PER_RAD = 50.0


class PlanError(ValueError):
    """A plan that cannot be executed; index/t_s locate the first bad waypoint when there is one."""

    def __init__(self, message: str, index: int | None = None, t_s: float | None = None) -> None:
        super().__init__(message)
        self.index = index
        self.t_s = t_s


@dataclass(frozen=True)
class Plan:
    mode: str  # "joint" or "cartesian"
    t_s: FloatArray  # (N,) uniformly spaced at 1/rate_hz, starting at 0
    alpha: FloatArray  # (N,4) rad
    cable_mm: FloatArray  # (N,8)
    tool_point_mm: FloatArray  # (N,3)
    max_cable_speed_mm_s: FloatArray  # (8,) peak |d length/dt| per cable over the plan
    duration_s: float


def _positive(name: str, v: float) -> float:
    if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return float(v)


def trapezoid(
    distance: float, max_speed: float, max_accel: float, rate_hz: float, max_setpoints: int = MAX_SETPOINTS
) -> tuple[FloatArray, FloatArray]:
    """Times (uniform at 1/rate_hz) and path positions 0..distance of the fastest trapezoidal profile.

    Triangular when the move is too short to reach max_speed. The duration is rounded up to a
    whole number of periods by slowing the profile down, which keeps both limits satisfied.
    """
    if not (math.isfinite(distance) and distance >= 0):
        raise ValueError(f"distance must be finite and >= 0, got {distance}")
    v, a, hz = _positive("max_speed", max_speed), _positive("max_accel", max_accel), _positive("rate_hz", rate_hz)
    if distance == 0.0:
        return np.zeros(1), np.zeros(1)
    scaling = fastest(distance / v, distance / a)  # one axis: A (s) and B (s^2)
    n = max(1, math.ceil(scaling.T * hz - 1e-9))
    if n + 1 > max_setpoints:
        raise PlanError(
            f"plan needs {n + 1} setpoints ({scaling.T:.2f} s at {hz:g} Hz), more than the cap of {max_setpoints}"
        )
    t = np.arange(n + 1) / hz
    s = distance * scaling.slowed(n / hz).sample(t)[0]
    s[-1] = distance
    return t, np.clip(s, 0.0, distance)


def _finish(model: RobotModel, mode: str, t: FloatArray, alpha: FloatArray, tool: FloatArray) -> Plan:
    cables = m.cable_lengths_batch(model, alpha)
    if len(t) > 1:
        speed = np.abs(np.diff(cables, axis=0)) / np.diff(t)[:, None]
        peak = speed.max(axis=0)
    else:
        peak = np.zeros(cables.shape[1])
    return Plan(mode, t, alpha, cables, tool, peak, float(t[-1]))


def _check_limits(model: RobotModel, alpha: FloatArray, t: FloatArray) -> None:
    over = np.abs(alpha) > model.limit + m.LIMIT_TOL_RAD
    if over.any():
        k, j = (int(v) for v in np.argwhere(over)[0])
        raise PlanError(
            f"waypoint {k} at t={t[k]:.3f} s: section {model.section_names[j]} = "
            f"{math.degrees(alpha[k, j]):.3f} deg beyond the limit +/-{math.degrees(model.limit[j]):.3f} deg",
            k,
            float(t[k]),
        )


def plan_joint(
    model: RobotModel,
    start: npt.ArrayLike,
    target_alpha: npt.ArrayLike,
    *,
    max_speed: float,
    max_accel: float,
    rate_hz: float,
    swab_held: bool = False,
    max_setpoints: int = MAX_SETPOINTS,
) -> Plan:
    """Straight line in joint space; max_speed (rad/s) and max_accel (rad/s^2) bound every joint."""
    a0 = m.check_alpha(model, start, "start")
    a1 = np.asarray(target_alpha, dtype=np.float64)
    if a1.shape != (N_SECTIONS,) or not np.isfinite(a1).all():
        raise ValueError(f"target_alpha must be {N_SECTIONS} finite angles, got {a1.tolist()}")
    delta = a1 - a0
    dist = float(np.abs(delta).max())
    t, s = trapezoid(dist, max_speed, max_accel, rate_hz, max_setpoints)
    frac = s / dist if dist > 0 else np.zeros_like(s)
    alpha = a0 + frac[:, None] * delta
    alpha[-1] = a1
    # Limits are checked per waypoint (not just the target) so the error names where it breaks.
    _check_limits(model, alpha, t)
    tool = m.fk_positions(model, alpha, swab_held=swab_held)
    return _finish(model, "joint", t, alpha, tool)


def _slerp(z0: FloatArray, z1: FloatArray, f: FloatArray) -> FloatArray:
    ang = math.atan2(float(np.linalg.norm(np.cross(z0, z1))), float(z0 @ z1))
    if ang < 1e-12:
        return np.repeat(z1[None], len(f), axis=0)
    if math.pi - ang < 1e-9:
        raise ValueError("direction is opposite to the current tool axis: the turn is ambiguous")
    w0 = np.sin((1 - f) * ang) / math.sin(ang)
    w1 = np.sin(f * ang) / math.sin(ang)
    return np.asarray(w0[:, None] * z0 + w1[:, None] * z1)


def plan_cartesian(
    model: RobotModel,
    start: npt.ArrayLike,
    target: npt.ArrayLike,
    *,
    direction: npt.ArrayLike | None = None,
    max_speed: float,
    max_accel: float,
    rate_hz: float,
    swab_held: bool = False,
    pos_tol_mm: float = 0.01,
    dir_tol_rad: float = math.radians(1.0),
    max_setpoints: int = MAX_SETPOINTS,
) -> Plan:
    """Straight tool-point line to target at max_speed mm/s, max_accel mm/s^2.

    With a direction the tool axis turns from its start direction to it along the great circle, in
    step with the line, as far as the one spare degree of freedom allows: positions are exact at
    every waypoint, the direction tolerance applies to the final one. IK runs waypoint to waypoint
    from the previous solution for continuity.
    """
    a0 = m.check_alpha(model, start, "start")
    p1 = np.asarray(target, dtype=np.float64)
    if p1.shape != (3,) or not np.isfinite(p1).all():
        raise ValueError(f"target must be 3 finite numbers (mm), got {p1.tolist()}")
    T0 = m.tool_pose(model, a0, swab_held)
    p0, z0 = T0[:3, 3], T0[:3, 2]
    u = None
    if direction is not None:
        u = np.asarray(direction, dtype=np.float64)
        if u.shape != (3,) or not np.isfinite(u).all() or np.linalg.norm(u) < 1e-9:
            raise ValueError(f"direction must be a finite nonzero 3-vector, got {u.tolist()}")
        u = u / np.linalg.norm(u)
    turn = 0.0 if u is None else math.atan2(float(np.linalg.norm(np.cross(z0, u))), float(z0 @ u))
    length = float(np.linalg.norm(p1 - p0))
    dist = max(length, turn * REORIENT_MM_PER_RAD)
    t, s = trapezoid(dist, max_speed, max_accel, rate_hz, max_setpoints)
    f = s / dist if dist > 0 else np.zeros_like(s)
    points = p0 + f[:, None] * (p1 - p0)
    points[-1] = p1
    dirs = None if u is None else _slerp(z0, u, f)
    alpha = np.empty((len(t), N_SECTIONS))
    alpha[0] = a0
    for k in range(1, len(t)):
        # The interpolated direction only guides intermediate waypoints (5 constraints on 4 angles
        # cannot all hold); the final waypoint must meet the direction tolerance.
        last = k == len(t) - 1
        r = ik.track_ik(
            model, points[k], alpha[k - 1], direction=None if dirs is None else dirs[k],
            swab_held=swab_held, pos_tol_mm=pos_tol_mm, dir_tol_rad=dir_tol_rad if last else math.pi,
        )  # fmt: skip
        if not r.reachable:
            raise PlanError(f"waypoint {k} at t={t[k]:.3f} s unreachable: {r.reason}", k, float(t[k]))
        jump = float(np.abs(r.alpha - alpha[k - 1]).max())
        if jump > MAX_JOINT_STEP_RAD:
            raise PlanError(
                f"waypoint {k} at t={t[k]:.3f} s: IK jumped {math.degrees(jump):.1f} deg from the previous "
                f"waypoint (branch change near a singularity or limit)",
                k,
                float(t[k]),
            )
        alpha[k] = r.alpha
    _check_limits(model, alpha, t)
    tool = m.fk_positions(model, alpha, swab_held=swab_held)
    return _finish(model, "cartesian", t, alpha, tool)
