"""The simulated stage controller's motion profiles: time-optimal, jerk-limited (Ruckig), blended through paths."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import ruckig

from services.interfaces.platform import MIN_SEGMENT_MM
from services.station.geometry import FloatArray

# Degrees of freedom: x, y, z (world, mm) and yaw (rad). Never `intermediate_positions`: the community
# edition sends those to a cloud API. Paths are chained pieces with non-zero junction velocities instead.
DOF = 4
_EPS = 1e-9


@dataclass(frozen=True)
class Limits:
    """Per-axis limits of the stage's drives (x, y, z the same) and of its yaw; speeds are per motion."""

    accel_mm_s2: float
    jerk_mm_s3: float
    yaw_rate_rad_s: float
    yaw_accel_rad_s2: float
    yaw_jerk_rad_s3: float
    blend_tolerance_mm: float  # how far a blended corner may leave the straight segments


class Profile:
    """One planned motion: consecutive Ruckig trajectories (the pieces), evaluated by time from its start."""

    def __init__(self, pieces: list[ruckig.Trajectory], segment_of: Sequence[int] = (),
                 junction_mm_s: Sequence[float] = ()) -> None:
        self.pieces = pieces
        self.starts = np.cumsum([0.0] + [p.duration for p in pieces])
        self.duration = float(self.starts[-1])
        seg = list(segment_of) or [0] * len(pieces)  # the path segment of each piece
        # When each segment ends (a path's junctions, then its end), and the planned junction speeds.
        self.segment_ends_s = [float(self.starts[i + 1]) for i in range(len(seg))
                               if i + 1 == len(seg) or seg[i + 1] != seg[i]]
        self.junction_mm_s = list(junction_mm_s)

    def at(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity and acceleration at time t (clamped to [0, duration])."""
        t = min(max(t, 0.0), self.duration)
        k = int(np.searchsorted(self.starts, t, side="right")) - 1
        k = min(max(k, 0), len(self.pieces) - 1)
        p, v, a = self.pieces[k].at_time(t - float(self.starts[k]))
        return np.asarray(p), np.asarray(v), np.asarray(a)


def _solve(inp: ruckig.InputParameter) -> ruckig.Trajectory:
    traj = ruckig.Trajectory(DOF)
    res = ruckig.Ruckig(DOF).calculate(inp, traj)
    if res not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise ValueError(f"no stage trajectory: ruckig says {res}")
    return traj


def _input(lim: Limits, p0: FloatArray, v0: FloatArray, p1: FloatArray, v1: FloatArray,
           vmax_xyz: FloatArray) -> ruckig.InputParameter:
    inp = ruckig.InputParameter(DOF)
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(p0), list(v0), [0.0] * DOF
    inp.target_position, inp.target_velocity, inp.target_acceleration = list(p1), list(v1), [0.0] * DOF
    inp.max_velocity = [*np.maximum(vmax_xyz, 0.0).tolist(), lim.yaw_rate_rad_s]
    inp.max_acceleration = [lim.accel_mm_s2] * 3 + [lim.yaw_accel_rad_s2]
    inp.max_jerk = [lim.jerk_mm_s3] * 3 + [lim.yaw_jerk_rad_s3]
    # Phase synchronisation: a rest-to-rest or collinear motion is a straight line in x, y, z (and yaw).
    inp.synchronization = ruckig.Synchronization.Phase
    return inp


def plan_goto(p0: FloatArray, p1: FloatArray, speed_mm_s: float, lim: Limits) -> Profile:
    """Rest to rest, straight, x/y/z/yaw synchronised; the path speed (x, y, z) never exceeds speed_mm_s."""
    d = p1[:3] - p0[:3]
    dist = float(np.linalg.norm(d))
    u = d / dist if dist > _EPS else np.zeros(3)
    zero = np.zeros(DOF)
    return Profile([_solve(_input(lim, p0, zero, p1, zero, speed_mm_s * np.abs(u)))])


def plan_stop(p: FloatArray, v: FloatArray, a: FloatArray, lim: Limits) -> Profile:
    """A controlled stop from the current state (Ruckig's velocity interface to zero), within the limits."""
    inp = ruckig.InputParameter(DOF)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(p), list(v), list(a)
    inp.target_velocity, inp.target_acceleration = [0.0] * DOF, [0.0] * DOF
    inp.max_velocity = [1e6] * DOF  # unused by the velocity interface, but validated
    inp.max_acceleration = [lim.accel_mm_s2] * 3 + [lim.yaw_accel_rad_s2]
    inp.max_jerk = [lim.jerk_mm_s3] * 3 + [lim.yaw_jerk_rad_s3]
    inp.synchronization = ruckig.Synchronization.Phase  # a straight stop from a straight motion
    return Profile([_solve(inp)])


def stop_time_s(speed_mm_s: float, lim: Limits) -> float:
    """How long a controlled stop from `speed_mm_s` along one axis takes (docs and tests)."""
    v = np.zeros(DOF)
    v[2] = speed_mm_s
    return plan_stop(np.zeros(DOF), v, np.zeros(DOF), lim).duration


def _ramp_s(dv: float, a: float, j: float) -> float:
    """Duration of a jerk-limited speed change by dv (from and to zero acceleration)."""
    dv = abs(dv)
    return 2.0 * math.sqrt(dv / j) if dv <= a * a / j else dv / a + a / j


def _ramp_mm(v0: float, v1: float, a: float, j: float) -> float:
    """Distance of that change: the profile is symmetric, so its mean speed is (v0 + v1) / 2."""
    return 0.5 * (v0 + v1) * _ramp_s(v1 - v0, a, j)


def _reachable(v_from: float, cap: float, length: float, a: float, j: float) -> float:
    """The highest speed <= cap that a speed-up from v_from reaches within `length` (bisection)."""
    if cap <= v_from or _ramp_mm(v_from, cap, a, j) <= length:
        return cap  # slowing down is the other pass's business
    lo, hi = v_from, cap
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _ramp_mm(v_from, mid, a, j) <= length else (lo, mid)
    return lo


def _corners(u: FloatArray, speeds: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Speed cap and direction at each junction: the lower segment speed, zero at a turn of 120 deg or more;
    along the slower segment (that one stays straight, the faster one rounds the corner), else the bisector."""
    n = len(speeds)
    vj = np.zeros(n + 1)  # vj[0] (start) and vj[n] (end) stay 0
    dirs = np.zeros((n + 1, 3))
    for k in range(1, n):
        c = float(u[k - 1] @ u[k])
        if c <= -0.5:
            continue  # a turn of 120 deg or more: stop there (a blend would leave the segments too far)
        vj[k] = min(speeds[k - 1], speeds[k])
        if c >= 1.0 - 1e-9 or speeds[k] < speeds[k - 1]:
            dirs[k] = u[k]
        elif speeds[k - 1] < speeds[k]:
            dirs[k] = u[k - 1]
        else:
            b = u[k - 1] + u[k]
            dirs[k] = b / np.linalg.norm(b)
    return vj, dirs


def _look_ahead(vj: FloatArray, lengths: FloatArray, lim: Limits) -> FloatArray:
    """Junction speeds that the straight parts' lengths allow: backward (what a segment can still shed
    before the junction after it), then forward (what it can gain after the junction before it)."""
    vj = vj.copy()
    a, j, n = lim.accel_mm_s2, lim.jerk_mm_s3, len(lengths)
    for k in range(n - 1, 0, -1):
        vj[k] = _reachable(vj[k + 1], vj[k], lengths[k], a, j)
    for k in range(1, n):
        vj[k] = _reachable(vj[k - 1], vj[k], lengths[k - 1], a, j)
    return vj


def _blend_mm(v: float, u: FloatArray, d: FloatArray, lim: Limits) -> float:
    """Length of the piece that turns a velocity v*u into v*d: 1.5x the distance the turn takes at v."""
    if v <= 0.0 or _along(d, u):
        return 0.0
    return 1.5 * v * _ramp_s(v * float(np.linalg.norm(u - d)), lim.accel_mm_s2, lim.jerk_mm_s3)


def _along(v: FloatArray, u: FloatArray) -> bool:
    return float(np.linalg.norm(np.cross(v, u))) <= _EPS + 1e-6 * float(np.linalg.norm(v))


def _caps(u: FloatArray, speed: float, v0: FloatArray, v1: FloatArray) -> FloatArray | None:
    """Per-axis speed caps whose norm is `speed` (so the path speed never exceeds it) and which hold the
    boundary velocities; None when they cannot (the junction speeds must come down)."""
    if _along(v0, u) and _along(v1, u):
        # Collinear: a straight line, all axes in phase (the max only absorbs rounding).
        return np.maximum(speed * np.abs(u), np.maximum(np.abs(v0), np.abs(v1)))
    b = np.maximum(np.abs(v0), np.abs(v1))
    room = speed * speed - float(b @ b)
    if room < 0.0:
        return None
    # At least the boundary velocities, the rest of the speed along the segment; the norm is `speed`.
    return np.sqrt(b * b + room * u * u)


def _deviation_mm(traj: ruckig.Trajectory, a: FloatArray, b: FloatArray) -> float:
    """The largest distance of a piece's x, y, z from the straight segment a-b (sampled every 2 ms)."""
    d = b - a
    ll = float(d @ d)
    worst = 0.0
    for t in np.linspace(0.0, traj.duration, max(3, int(traj.duration / 0.002) + 1)):
        p = np.asarray(traj.at_time(float(t))[0][:3])
        s = min(max(float((p - a) @ d) / ll, 0.0), 1.0)
        worst = max(worst, float(np.linalg.norm(p - (a + s * d))))
    return worst


def _segment_states(k: int, points: FloatArray, u: FloatArray, lengths: FloatArray, vj: FloatArray,
                    dirs: FloatArray, lim: Limits) -> list[tuple[FloatArray, FloatArray, bool]]:
    """The states a segment's pieces run between: (x, y, z, velocity, blend?), a blend piece at a rounded
    corner (at most 0.4 of the segment), a straight piece between."""
    rs = min(_blend_mm(vj[k], u[k], dirs[k], lim), 0.4 * lengths[k])
    re = min(_blend_mm(vj[k + 1], u[k], dirs[k + 1], lim), 0.4 * lengths[k])
    states = [(points[k], vj[k] * dirs[k], False)]
    if rs > 0.0:
        states.append((points[k] + rs * u[k], vj[k] * u[k], True))
    if re > 0.0:
        states.append((points[k + 1] - re * u[k], vj[k + 1] * u[k], False))
    states.append((points[k + 1], vj[k + 1] * dirs[k + 1], re > 0.0))
    return states


def plan_path(p0: FloatArray, deltas_world: FloatArray, speeds: Sequence[float], lim: Limits) -> Profile:
    """Straight segments from p0 (x, y, z world mm; yaw held), passed through without stopping.

    The speed at a junction is at most the lower of its two segments' speeds and no segment's speed is
    exceeded inside it (per-axis caps whose norm is the segment's speed). A corner (a turn below 120 deg) is
    rounded by a short blend piece inside the faster segment, within `blend_tolerance_mm` of its straight
    line; where that does not hold, the junction speed is halved, down to a stop at that corner.
    """
    d = np.asarray(deltas_world, dtype=np.float64).reshape(-1, 3)
    sp = np.asarray(speeds, dtype=np.float64)
    lengths = np.linalg.norm(d, axis=1)
    if len(sp) != len(d) or len(d) == 0 or np.any(lengths < MIN_SEGMENT_MM) or np.any(sp <= 0.0):
        raise ValueError("a path needs segments of at least 1 um, each with a positive speed")
    u = d / lengths[:, None]
    points = np.vstack([p0[:3], p0[:3] + np.cumsum(d, axis=0)])
    cap, dirs = _corners(u, sp)
    n = len(sp)
    # The straight parts are what is left between the blends (at most 0.4 of a segment at each end).
    blends = [_blend_mm(cap[k], u[k], dirs[k], lim) + _blend_mm(cap[k + 1], u[k], dirs[k + 1], lim) for k in range(n)]
    vj = _look_ahead(cap, np.maximum(lengths - np.array(blends), 0.2 * lengths), lim)
    for _ in range(12 * n + 4):
        pieces: list[ruckig.Trajectory] = []
        segment_of: list[int] = []
        bad: set[int] = set()
        for k in range(n):
            states = _segment_states(k, points, u, lengths, vj, dirs, lim)
            for (q0, v0, _), (q1, v1, blend) in itertools.pairwise(states):
                caps = _caps(u[k], float(sp[k]), v0, v1)
                if caps is None:
                    bad.add(k)
                    break
                traj = _solve(_input(lim, np.append(q0, p0[3]), np.append(v0, 0.0), np.append(q1, p0[3]),
                                     np.append(v1, 0.0), caps))
                if (blend or not (_along(v0, u[k]) and _along(v1, u[k]))) and \
                        _deviation_mm(traj, points[k], points[k + 1]) > lim.blend_tolerance_mm:
                    bad.add(k)
                    break
                pieces.append(traj)
                segment_of.append(k)
        if not bad:
            return Profile(pieces, segment_of, vj[1:-1].tolist())
        for k in bad:  # slow down the corners of a segment that failed, to a stop after a few halvings
            for jn in (k, k + 1):
                if 0 < jn < n:
                    vj[jn] = 0.0 if vj[jn] < 0.05 * min(sp[jn - 1], sp[jn]) else 0.5 * vj[jn]
    raise ValueError("no blended stage path within the limits")  # not reached: all-stop pieces always work
