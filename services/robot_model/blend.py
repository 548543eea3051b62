"""Joint paths through via points without stopping: Ruckig segments chained with non-zero junction velocities.

Each segment between two consecutive waypoints is planned by Ruckig from the state at its start (position,
velocity, zero acceleration) to the state at its end, time-synchronised over the axes. A segment with both
ends at rest is the straight line between them (Ruckig's phase synchronisation, profile.line), like a plain
point-to-point move.

Junction velocities are chosen per axis from the neighbouring segments: an axis that keeps its direction
through a via passes it at the smaller of the two segments' peak speeds on their own (rest-to-rest) lines; an
axis that reverses or stands still passes it at rest. A segment is kept only if Ruckig plans it within the
limits and it is monotone in every axis (no overshoot past either waypoint, so the path stays in the box of
its waypoints, hence inside the joint limits); otherwise the velocities at its ends are halved and it is
planned again, and after `RETRIES` halvings they are zero (then it is the rest-to-rest line, always feasible).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .profile import TINY, ProfileError, Ruck, line, line_limits, segment

F = npt.NDArray[np.float64]
RETRIES = 6
# How far (rad) an axis may pass a waypoint before the segment counts as overshooting: Ruckig's rounding.
OVERSHOOT_TOL = 1e-9


@dataclass(frozen=True)
class LineSegment:
    """The straight line from p0 to p0 + d, at rest at both ends (s from 0 to 1 on `s`)."""

    p0: F
    d: F
    s: Ruck

    @property
    def duration(self) -> float:
        return self.s.duration

    def sample(self, t: npt.ArrayLike) -> tuple[F, F, F]:
        s, v, a = self.s.sample(t)
        return self.p0 + self.d * np.clip(s, 0.0, 1.0), self.d * v, self.d * a


Segment = LineSegment | Ruck


def straight(p0: F, p1: F, v: F, a: F, j: F) -> LineSegment:
    d = p1 - p0
    return LineSegment(p0, d, line(1.0 if np.abs(d).max() > TINY else 0.0, *line_limits(d, v, a, j)))


@dataclass(frozen=True)
class Chain:
    """Segments played one after the other; `starts[k]` is when segment k starts (and waypoint k is passed)."""

    segments: list[Segment]
    starts: F
    junction_v: F  # (waypoints, axes): the velocity at each waypoint (zero at both ends)

    @property
    def duration(self) -> float:
        return float(self.starts[-1] + self.segments[-1].duration) if self.segments else 0.0

    def sample(self, t: npt.ArrayLike) -> tuple[F, F, F]:
        """Position, velocity, acceleration at times t (1-D array): shape (len(t), axes)."""
        tt = np.atleast_1d(np.asarray(t, dtype=np.float64))
        k = np.clip(np.searchsorted(self.starts, tt, side="right") - 1, 0, len(self.segments) - 1)
        n = self.junction_v.shape[1]
        out = np.empty((3, tt.size, n))
        for i, seg in enumerate(self.segments):
            sel = k == i
            if sel.any():
                p, v, a = seg.sample(tt[sel] - self.starts[i])
                out[0, sel], out[1, sel], out[2, sel] = p, v, a
        return out[0], out[1], out[2]


def junctions(points: F, v: F, a: F, j: F) -> F:
    """The initial junction velocities: per axis, the slower neighbour's line peak if the direction is kept."""
    n_pts, n = points.shape
    d = np.diff(points, axis=0)
    peak = np.array([dk * float(line(1.0, *line_limits(dk, v, a, j)).peaks()[0][0]) if np.abs(dk).max() > TINY
                     else np.zeros(n) for dk in d])
    jv = np.zeros((n_pts, n))
    for k in range(1, n_pts - 1):
        keep = np.sign(d[k - 1]) * np.sign(d[k]) > 0
        jv[k] = np.where(keep, np.sign(d[k]) * np.minimum(np.abs(peak[k - 1]), np.abs(peak[k])), 0.0)
    return jv


def _plan_segment(p0: F, p1: F, v0: F, v1: F, v: F, a: F, j: F, lo: F | None, hi: F | None) -> Segment | None:
    """A segment, or None when Ruckig refuses it or it overshoots a waypoint in some axis."""
    if not (v0.any() or v1.any()):
        return straight(p0, p1, v, a, j)
    try:
        seg = segment(p0, p1, v, a, j, v0=v0, v1=v1, lo=lo, hi=hi)
    except ProfileError:
        return None
    lo_w, hi_w = np.minimum(p0, p1) - OVERSHOOT_TOL, np.maximum(p0, p1) + OVERSHOOT_TOL
    ext = seg.traj.position_extrema
    if any(b.min < lo_w[i] or b.max > hi_w[i] for i, b in enumerate(ext)):
        return None
    return seg


def chain(points: npt.ArrayLike, v: npt.ArrayLike, a: npt.ArrayLike, j: npt.ArrayLike,
          lo: npt.ArrayLike | None = None, hi: npt.ArrayLike | None = None, blend: bool = True) -> Chain:
    """The path through `points` (waypoints, axes), at rest at the first and last; `blend` False stops at each."""
    P = np.asarray(points, dtype=np.float64)
    n_pts, n = P.shape
    vv, aa, jj = (np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)) for x in (v, a, j))
    lo_a = None if lo is None else np.broadcast_to(np.asarray(lo, dtype=np.float64), (n,))
    hi_a = None if hi is None else np.broadcast_to(np.asarray(hi, dtype=np.float64), (n,))
    jv = junctions(P, vv, aa, jj) if blend and n_pts > 2 else np.zeros((n_pts, n))
    segs: list[Segment | None] = [None] * (n_pts - 1)
    for _ in range(RETRIES + 1):
        bad = []
        for k in range(n_pts - 1):
            if segs[k] is None:
                segs[k] = _plan_segment(P[k], P[k + 1], jv[k], jv[k + 1], vv, aa, jj, lo_a, hi_a)
                if segs[k] is None:
                    bad.append(k)
        if not bad:
            break
        for k in bad:  # slow both ends of a failed segment, and replan its neighbours (they share them)
            jv[k] *= 0.5
            jv[k + 1] *= 0.5
            for m in (k - 1, k + 1):
                if 0 <= m < n_pts - 1:
                    segs[m] = None
    while any(s is None for s in segs):  # after the retries: rest at the ends of what still fails
        k = segs.index(None)
        jv[k] = 0.0
        jv[k + 1] = 0.0
        for m in (k - 1, k, k + 1):  # each pass zeroes a junction more, so this ends (all at rest: lines)
            if 0 <= m < n_pts - 1:
                segs[m] = _plan_segment(P[m], P[m + 1], jv[m], jv[m + 1], vv, aa, jj, lo_a, hi_a)
    done = [s for s in segs if s is not None]
    if len(done) != n_pts - 1:  # a rest-to-rest line never fails: unreachable
        raise ProfileError("a segment could not be planned even at rest")
    starts = np.concatenate([[0.0], np.cumsum([s.duration for s in done])[:-1]]) if done else np.zeros(1)
    return Chain(done, starts, jv)
