"""Motion planning with Ruckig: joint plans (through via points, blended) and Cartesian lines, every setpoint checked.

Joint plans time-scale the angles with Ruckig within the requested angle speed, acceleration and jerk; when
cable limits are given, the cables' speed, acceleration and jerk along the plan are measured on a dense
sampling and, if a cable would be too fast, the angle limits are scaled (speed by k, acceleration by k^2,
jerk by k^3: the same path, played slower) and the plan is made again. Cartesian plans time-scale the path
parameter along the tool line with a one-DoF Ruckig profile; the orientation follows it as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from services.robot_model import blend, ik
from services.robot_model import model as m
from services.robot_model.profile import ProfileError, line
from services.robot_model.robot import N_CABLES, N_SECTIONS, FloatArray, RobotModel

MAX_SETPOINTS = 20000
MAX_VIA = 16
DEFAULT_JOINT_JERK_RAD_S3 = 50.0
DEFAULT_JERK_MM_S3 = 2000.0
# A larger step between consecutive IK solutions means the solver changed branch mid-path.
MAX_JOINT_STEP_RAD = math.radians(5.0)
# Pure re-orientation has no path length: count each radian of tool-axis turn as this many mm.
REORIENT_MM_PER_RAD = 50.0
# Cable limits are checked on this dense a sampling (finite differences), aiming this far under each limit
# (the finite differences at the plan rate, which the motors check, are then within it as well).
CHECK_HZ = 250.0
CABLE_MARGIN = 0.99
SCALE_ITERATIONS = 12


class PlanError(ValueError):
    """A plan that cannot be executed; index/t_s locate the first bad waypoint when there is one."""

    def __init__(self, message: str, index: int | None = None, t_s: float | None = None) -> None:
        super().__init__(message)
        self.index = index
        self.t_s = t_s


@dataclass(frozen=True)
class CableLimits:
    """Per-cable limits (8,) the motors enforce: mm/s, mm/s^2, mm/s^3."""

    speed_mm_s: FloatArray
    accel_mm_s2: FloatArray
    jerk_mm_s3: FloatArray


@dataclass(frozen=True)
class Plan:
    mode: str  # "joint" or "cartesian"
    t_s: FloatArray  # (N,) uniformly spaced at 1/rate_hz, starting at 0
    alpha: FloatArray  # (N,4) rad
    cable_mm: FloatArray  # (N,8)
    tool_point_mm: FloatArray  # (N,3)
    max_cable_speed_mm_s: FloatArray  # (8,) peak |d length/dt| per cable over the plan's setpoints
    duration_s: float
    via_t_s: FloatArray = field(default_factory=lambda: np.zeros(0))  # when the plan passes each via point
    scale: float = 1.0  # the factor applied to the requested limits so that the cables stay within theirs


def _positive(name: str, v: float) -> float:
    if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return float(v)


def _grid(duration: float, hz: float, max_setpoints: int) -> FloatArray:
    """Setpoint times at 1/hz from 0 to the first multiple of the period at or after the duration."""
    n = max(1, math.ceil(duration * hz - 1e-9)) if duration > 0 else 0
    if n + 1 > max_setpoints:
        raise PlanError(
            f"plan needs {n + 1} setpoints ({duration:.2f} s at {hz:g} Hz), more than the cap of {max_setpoints}"
        )
    return np.arange(n + 1) / hz


def time_scaling(distance: float, max_speed: float, max_accel: float, max_jerk: float, rate_hz: float,
                 max_setpoints: int = MAX_SETPOINTS) -> tuple[FloatArray, FloatArray]:
    """Times (uniform at 1/rate_hz) and path positions 0..distance of the fastest Ruckig profile within the
    limits; the last setpoint, at the next whole period after the profile ends, is exactly `distance`."""
    if not (math.isfinite(distance) and distance >= 0):
        raise ValueError(f"distance must be finite and >= 0, got {distance}")
    v, a = _positive("max_speed", max_speed), _positive("max_accel", max_accel)
    j, hz = _positive("max_jerk", max_jerk), _positive("rate_hz", rate_hz)
    if distance == 0.0:
        return np.zeros(1), np.zeros(1)
    prof = line(distance, v, a, j)
    t = _grid(prof.duration, hz, max_setpoints)
    s = np.clip(prof.sample(t)[0][:, 0], 0.0, distance)
    s[-1] = distance
    return t, s


def _peaks(cables: FloatArray, h: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    z = np.zeros(cables.shape[1])
    if len(cables) < 2:
        return z, z, z
    v = np.abs(np.diff(cables, axis=0)).max(axis=0) / h
    a = np.abs(np.diff(cables, 2, axis=0)).max(axis=0) / h**2 if len(cables) > 2 else z
    jk = np.abs(np.diff(cables, 3, axis=0)).max(axis=0) / h**3 if len(cables) > 3 else z
    return v, a, jk


def _over(limits: CableLimits, pv: FloatArray, pa: FloatArray, pj: FloatArray | None) -> float:
    """How much the limits must be scaled (>1: too fast): speed ratio, sqrt of accel's, cbrt of jerk's."""
    r = max(float(np.max(pv / (limits.speed_mm_s * CABLE_MARGIN))),
            math.sqrt(float(np.max(pa / (limits.accel_mm_s2 * CABLE_MARGIN)))))
    if pj is not None:
        r = max(r, math.cbrt(float(np.max(pj / (limits.jerk_mm_s3 * CABLE_MARGIN)))))
    return r


def _finish(model: RobotModel, mode: str, t: FloatArray, alpha: FloatArray, tool: FloatArray,
            via_t: FloatArray | None = None, scale: float = 1.0) -> Plan:
    cables = m.cable_lengths_batch(model, alpha)
    if len(t) > 1:
        speed = np.abs(np.diff(cables, axis=0)) / np.diff(t)[:, None]
        peak = speed.max(axis=0)
    else:
        peak = np.zeros(cables.shape[1])
    return Plan(mode, t, alpha, cables, tool, peak, float(t[-1]), np.zeros(0) if via_t is None else via_t, scale)


def _beyond(model: RobotModel, a: FloatArray) -> int | None:
    over = np.abs(a) > model.limit + m.LIMIT_TOL_RAD
    return int(np.argmax(over)) if over.any() else None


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


def _angles(model: RobotModel, name: str, a: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != (N_SECTIONS,) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be {N_SECTIONS} finite angles, got {np.asarray(a).tolist()}")
    j = _beyond(model, arr)
    if j is not None:
        raise PlanError(f"{name}: section {model.section_names[j]} = {math.degrees(arr[j]):.3f} deg is beyond "
                        f"the limit +/-{math.degrees(model.limit[j]):.3f} deg (unreachable)")
    return arr


def plan_joint(
    model: RobotModel,
    start: npt.ArrayLike,
    target_alpha: npt.ArrayLike,
    *,
    max_speed: float,
    max_accel: float,
    max_jerk: float = DEFAULT_JOINT_JERK_RAD_S3,
    rate_hz: float,
    via: npt.ArrayLike | None = None,
    blend_via: bool = True,
    cable_limits: CableLimits | None = None,
    swab_held: bool = False,
    max_setpoints: int = MAX_SETPOINTS,
) -> Plan:
    """Start -> via points -> target in joint space within max_speed (rad/s), max_accel (rad/s^2) and max_jerk
    (rad/s^3) per joint, through the via points without stopping (`blend_via` False: stop at each), and
    within `cable_limits` when given (the angle limits are scaled down until every cable is)."""
    a0 = m.check_alpha(model, start, "start")
    a1 = _angles(model, "target_alpha", target_alpha)
    vias = np.zeros((0, N_SECTIONS)) if via is None else np.asarray(via, dtype=np.float64)
    if vias.size and (vias.ndim != 2 or vias.shape[1] != N_SECTIONS):
        raise ValueError(f"via must be a list of {N_SECTIONS}-angle waypoints, got shape {vias.shape}")
    if len(vias) > MAX_VIA:
        raise ValueError(f"via: at most {MAX_VIA} via points, got {len(vias)}")
    vias = np.array([_angles(model, f"via {i}", v) for i, v in enumerate(vias)]).reshape(-1, N_SECTIONS)
    v, a = _positive("max_speed", max_speed), _positive("max_accel", max_accel)
    j, hz = _positive("max_jerk", max_jerk), _positive("rate_hz", rate_hz)
    pts = np.vstack([a0, vias, a1])
    # A waypoint equal to the one before it adds nothing (and a zero-length segment has no direction).
    keep = np.concatenate([[True], np.abs(np.diff(pts, axis=0)).max(axis=1) > 1e-12])
    owner = np.cumsum(keep) - 1  # each original waypoint -> its kept one
    pts = pts[keep]
    k = 1.0
    for _ in range(SCALE_ITERATIONS):
        try:
            ch = blend.chain(pts, v * k, a * k * k, j * k**3, -model.limit, model.limit, blend_via)
        except ProfileError as exc:
            raise PlanError(f"joint plan: {exc}") from exc
        if cable_limits is None or ch.duration == 0.0:
            break
        h = 1.0 / max(hz, CHECK_HZ)
        dense = ch.sample(np.arange(math.ceil(ch.duration / h) + 1) * h)[0]
        r = _over(cable_limits, *_peaks(m.cable_lengths_batch(model, np.clip(dense, -model.limit, model.limit)), h))
        if r <= 1.0:
            break
        k /= r * 1.001
    else:
        raise PlanError(f"joint plan: the cables stay over their limits even with the angle limits scaled by {k:.3g}")
    t = _grid(ch.duration, hz, max_setpoints)
    if len(t) == 1 and not np.array_equal(a0, a1):  # a travel below 1e-12 rad: one period to get there
        t = np.array([0.0, 1.0 / hz])
    alpha = ch.sample(t)[0] if ch.duration > 0 else np.vstack([a0, a1])[-len(t):].copy()
    alpha[0], alpha[-1] = a0, a1
    # Limits are checked per setpoint (not just the waypoints) so the error names where it breaks.
    _check_limits(model, alpha, t)
    tool = m.fk_positions(model, alpha, swab_held=swab_held)
    via_t = np.append(ch.starts, ch.duration)[owner[1:-1]] if len(vias) else np.zeros(0)
    return _finish(model, "joint", t, alpha, tool, via_t, k)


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
    max_jerk: float = DEFAULT_JERK_MM_S3,
    rate_hz: float,
    cable_limits: CableLimits | None = None,
    swab_held: bool = False,
    pos_tol_mm: float = 0.01,
    dir_tol_rad: float = math.radians(1.0),
    max_setpoints: int = MAX_SETPOINTS,
) -> Plan:
    """Straight tool-point line to target within max_speed mm/s, max_accel mm/s^2, max_jerk mm/s^3 (Ruckig).

    With a direction the tool axis turns from its start direction to it along the great circle, in
    step with the line, as far as the one spare degree of freedom allows: positions are exact at
    every waypoint, the direction tolerance applies to the final one. IK runs waypoint to waypoint
    from the previous solution for continuity. With cable limits, the setpoints' cable speeds and
    accelerations (what the motors check) are kept within them by scaling the line's limits.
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
    k = 1.0
    for _ in range(4):
        t, s = time_scaling(dist, max_speed * k, max_accel * k * k, max_jerk * k**3, rate_hz, max_setpoints)
        alpha = _track(model, a0, p0, p1, z0, u, t, s, dist, swab_held, pos_tol_mm, dir_tol_rad)
        if cable_limits is None or len(t) < 3:
            break
        r = _over(cable_limits, *_peaks(m.cable_lengths_batch(model, alpha), 1.0 / rate_hz)[:2], None)
        if r <= 1.0:
            break
        k /= r * 1.001
    _check_limits(model, alpha, t)
    tool = m.fk_positions(model, alpha, swab_held=swab_held)
    return _finish(model, "cartesian", t, alpha, tool, scale=k)


def _track(model: RobotModel, a0: FloatArray, p0: FloatArray, p1: FloatArray, z0: FloatArray,
           u: FloatArray | None, t: FloatArray, s: FloatArray, dist: float, swab_held: bool,
           pos_tol_mm: float, dir_tol_rad: float) -> FloatArray:
    """IK along the line at path positions s (of dist), waypoint to waypoint."""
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
    return alpha


__all__ = ["MAX_VIA", "N_CABLES", "CableLimits", "Plan", "PlanError", "plan_cartesian", "plan_joint", "time_scaling"]
