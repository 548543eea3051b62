"""The simulated stage controller's motion profiles: time-optimal, jerk-limited (Ruckig), blended along paths."""

from __future__ import annotations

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
COLLINEAR_DEG = 0.1  # a junction turning less than this is "straight on"


@dataclass(frozen=True)
class Limits:
    """Per-axis limits of the stage's drives (x, y, z the same) and of its yaw; speeds are per motion."""

    accel_mm_s2: float
    jerk_mm_s3: float
    yaw_rate_rad_s: float
    yaw_accel_rad_s2: float
    yaw_jerk_rad_s3: float
    # The drives' quick-stop deceleration (CiA 402's quick-stop option), used by every controlled stop:
    # motions are gentle for the flexible arm's sake, a stop near a person must be short.
    stop_accel_mm_s2: float = 5_000.0
    stop_jerk_mm_s3: float = 500_000.0
    stop_yaw_accel_rad_s2: float = 12.5
    stop_yaw_jerk_rad_s3: float = 1_250.0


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
    try:
        res = ruckig.Ruckig(DOF).calculate(inp, traj)
    except ruckig.RuckigError as exc:  # invalid input
        raise ValueError(f"no stage trajectory: {exc}".replace("\n", " ")) from None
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
    """A controlled stop from the current state (Ruckig's velocity interface to zero), within the quick-stop limits."""
    inp = ruckig.InputParameter(DOF)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(p), list(v), list(a)
    inp.target_velocity, inp.target_acceleration = [0.0] * DOF, [0.0] * DOF
    inp.max_velocity = [1e6] * DOF  # unused by the velocity interface, but validated
    inp.max_acceleration = [lim.stop_accel_mm_s2] * 3 + [lim.stop_yaw_accel_rad_s2]
    inp.max_jerk = [lim.stop_jerk_mm_s3] * 3 + [lim.stop_yaw_jerk_rad_s3]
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


def _junction_caps(u: FloatArray, speeds: FloatArray) -> FloatArray:
    """The speed cap at each junction: the lower of its segments' speeds where the path goes straight on
    (within COLLINEAR_DEG), else 0: a corner is taken with an exact stop (see plan_path)."""
    n = len(speeds)
    cap = np.zeros(n + 1)  # cap[0] (start) and cap[n] (end) stay 0
    for k in range(1, n):
        if float(u[k - 1] @ u[k]) >= math.cos(math.radians(COLLINEAR_DEG)):
            cap[k] = min(speeds[k - 1], speeds[k])
    return cap


def _look_ahead(vj: FloatArray, lengths: FloatArray, lim: Limits) -> FloatArray:
    """Junction speeds that the segments' lengths allow: backward (what a segment can still shed before
    the junction after it), then forward (what it can gain after the junction before it)."""
    vj = vj.copy()
    a, j, n = lim.accel_mm_s2, lim.jerk_mm_s3, len(lengths)
    for k in range(n - 1, 0, -1):
        vj[k] = _reachable(vj[k + 1], vj[k], lengths[k], a, j)
    for k in range(1, n):
        vj[k] = _reachable(vj[k - 1], vj[k], lengths[k - 1], a, j)
    return vj


def plan_path(p0: FloatArray, deltas_world: FloatArray, speeds: Sequence[float], lim: Limits) -> Profile:
    """Straight segments from p0 (x, y, z world mm; yaw held), each from the previous one's end.

    Where the path goes straight on (a change of speed along one axis: approach fast then press slow,
    lift slowly out of a sleeve then fast), the stage passes the junction without stopping, at the lower
    of the two speeds (less where a segment is too short to reach it); it slows down inside the faster
    segment before a slower one and speeds up only after leaving it, and no segment's speed is exceeded
    inside it. A corner is taken with an exact stop: a corner rounded while still passing through the
    junction, within 0.5 mm (up to 10 mm) of the segments, measured no faster than the exact stop with
    these limits, and the stop keeps every segment exactly straight (docs/platform.md).
    """
    d = np.asarray(deltas_world, dtype=np.float64).reshape(-1, 3)
    sp = np.asarray(speeds, dtype=np.float64)
    lengths = np.linalg.norm(d, axis=1)
    if len(sp) != len(d) or len(d) == 0 or np.any(lengths < MIN_SEGMENT_MM) or np.any(sp <= 0.0):
        raise ValueError("a path needs segments of at least 1 um, each with a positive speed")
    u = d / lengths[:, None]
    points = np.vstack([p0[:3], p0[:3] + np.cumsum(d, axis=0)])
    vj = _look_ahead(_junction_caps(u, sp), lengths, lim)
    # One direction per junction, shared by both pieces (the velocity stays continuous): the mean of the
    # two segments' directions, the same as both where the path goes exactly straight on.
    dirs = np.zeros((len(sp) + 1, 3))
    for k in range(1, len(sp)):
        if vj[k] > 0.0:
            b = u[k - 1] + u[k]
            dirs[k] = b / np.linalg.norm(b)
    pieces = []
    for k in range(len(sp)):
        # Velocities along the segment at both ends: Ruckig's phase synchronisation keeps it a straight line;
        # per-axis caps speed * |u| make the path speed's cap exactly the segment's speed (the max only
        # absorbs a junction within COLLINEAR_DEG).
        v0, v1 = vj[k] * dirs[k], vj[k + 1] * dirs[k + 1]
        caps = np.maximum(float(sp[k]) * np.abs(u[k]), np.maximum(np.abs(v0), np.abs(v1)))
        pieces.append(_solve(_input(lim, np.append(points[k], p0[3]), np.append(v0, 0.0),
                                    np.append(points[k + 1], p0[3]), np.append(v1, 0.0), caps)))
    return Profile(pieces, range(len(sp)), vj[1:-1].tolist())
