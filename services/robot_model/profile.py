"""Time-optimal, jerk-limited time scaling from Ruckig, shared by every planner; and the firmware's segment shapes.

Three shapes of problem, all solved by Ruckig (community edition, offline: `intermediate_positions` is never
set, it needs the cloud API):
- `line`: one path parameter s from 0 to a distance, fastest within (v, a, j) or lasting exactly a duration.
  Several axes moving on a straight line x0 + D s/|D| (the motors' synchronised moves, the Cartesian tool
  line, a joint-space line) use it with the tightest of their limits divided by their share of the travel:
  that is Ruckig's phase synchronisation, exact by construction (all axes start, stay on the line and arrive
  together).
- `segment`: several axes from one state (position, velocity) to another, time-synchronised (Ruckig
  Synchronization.Time): the segments of a blended path through via points.
- `brake`: a synchronised stop from a velocity vector: its scalar speed factor falls from 1 to 0 within every
  axis's acceleration and jerk limit (Ruckig's velocity interface on one DoF), so the axes keep their
  velocity ratios (the shape of the motion) while they stop.
A jerk limit of inf gives Ruckig's acceleration-limited (trapezoidal) profiles.

`shape` is the motor firmware's normalised segment shape (docs/motor-protocol.md `MOVE ... T|S`), not a planner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import ruckig

F = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi
TINY = 1e-12


class ProfileError(ValueError):
    """Inputs Ruckig cannot plan (non-finite, non-positive limits) or a result it refused; the text says why."""


class TooShort(ProfileError):
    """A requested duration below what the limits allow; `t_min` is the shortest one they do."""

    def __init__(self, duration: float, t_min: float) -> None:
        super().__init__(f"duration {duration:.4f} s is too short: the limits need at least {t_min:.4f} s")
        self.duration = duration
        self.t_min = t_min


def _limit(name: str, v: npt.ArrayLike, n: int, allow_inf: bool = False) -> F:
    arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy()
    ok = (arr > 0) & (np.isfinite(arr) | (allow_inf & np.isposinf(arr)))
    if not ok.all():
        raise ProfileError(f"{name} must be positive{' (inf allowed)' if allow_inf else ''} and finite, got "
                           f"{arr.tolist()}")
    return arr


def _finite(name: str, v: npt.ArrayLike, n: int) -> F:
    arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy()
    if not np.isfinite(arr).all():
        raise ProfileError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _solve(inp: ruckig.InputParameter, n: int, what: str) -> ruckig.Trajectory:
    traj = ruckig.Trajectory(n)
    try:
        res = ruckig.Ruckig(n).calculate(inp, traj)
    except (ruckig.RuckigError, RuntimeError) as exc:  # invalid input, named by Ruckig
        raise ProfileError(f"{what}: {str(exc).strip()}") from exc
    if res not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise ProfileError(f"{what}: Ruckig refused it ({res.name})")
    return traj


@dataclass(frozen=True)
class Ruck:
    """A Ruckig trajectory of `dofs` axes; sample it at any time (clamped to [0, duration])."""

    traj: ruckig.Trajectory
    dofs: int

    @property
    def duration(self) -> float:
        return float(self.traj.duration)

    def sample(self, t: float | npt.ArrayLike) -> tuple[F, F, F]:
        """Position, velocity, acceleration at time(s) t: shape (dofs,) for a scalar, (len(t), dofs) else."""
        tt = np.asarray(t, dtype=np.float64)
        flat = np.clip(tt.reshape(-1), 0.0, self.duration)
        out = np.empty((3, flat.size, self.dofs))
        sections = self.traj.profiles
        if len(sections) == 1 and all(pr.brake.duration == 0.0 for pr in sections[0]):
            for i, pr in enumerate(sections[0]):  # vectorised: the 7 constant-jerk phases of each axis
                out[:, :, i] = _phases(pr, flat)
        else:  # a brake pre-phase (a start beyond the limits): Ruckig's own sampling
            at = self.traj.at_time
            for k, tk in enumerate(flat):
                p, v, a = at(float(tk))
                out[0, k], out[1, k], out[2, k] = p, v, a
        shp = (*tt.shape, self.dofs)
        return out[0].reshape(shp), out[1].reshape(shp), out[2].reshape(shp)

    def peaks(self) -> tuple[F, F, F]:
        """Per-axis peak |velocity|, |acceleration|, |jerk|, exact from Ruckig's phase profiles."""
        pv, pa, pj = (np.zeros(self.dofs) for _ in range(3))
        for sect in self.traj.profiles:
            for i, pr in enumerate(sect):
                pv[i] = max(pv[i], *(abs(x) for x in pr.v))
                pa[i] = max(pa[i], *(abs(x) for x in pr.a))
                live = [abs(j) for j, dt in zip(pr.j, pr.t, strict=True) if dt > 0.0]
                pj[i] = max(pj[i], *live, 0.0)
        return pv, pa, pj


def _phases(pr: ruckig.Profile, t: F) -> F:
    """(3, len(t)) position, velocity, acceleration of one axis's profile: phase k from its start state
    (p, v, a)[k] with constant jerk j[k]."""
    ends = np.cumsum(pr.t)
    k = np.minimum(np.searchsorted(ends, t, side="right"), len(pr.t) - 1)
    starts = np.concatenate([[0.0], ends[:-1]])
    dt = np.minimum(t - starts[k], np.asarray(pr.t)[k])
    p0, v0, a0 = (np.asarray(x)[:-1][k] for x in (pr.p, pr.v, pr.a))
    j = np.nan_to_num(np.asarray(pr.j, dtype=np.float64), posinf=0.0, neginf=0.0)[k]
    return np.stack([p0 + dt * (v0 + dt * (a0 / 2 + dt * j / 6)), v0 + dt * (a0 + dt * j / 2), a0 + dt * j])


def line(distance: float, v: float, a: float, j: float, duration: float | None = None) -> Ruck:
    """s(t) from 0 to `distance` at rest at both ends: the fastest within v, a, j (j may be inf), or exactly
    `duration` s (TooShort when the limits need longer)."""
    d = float(_finite("distance", distance, 1)[0])
    if d < 0:
        raise ProfileError(f"distance must be >= 0, got {d}")
    inp = ruckig.InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [d]
    inp.max_velocity = _limit("max velocity", v, 1).tolist()
    inp.max_acceleration = _limit("max acceleration", a, 1).tolist()
    inp.max_jerk = _limit("max jerk", j, 1, allow_inf=True).tolist()
    if duration is not None:
        if not (math.isfinite(duration) and duration >= 0):
            raise ProfileError(f"duration must be finite and >= 0, got {duration}")
        inp.minimum_duration = float(duration)
    r = Ruck(_solve(inp, 1, "line"), 1)
    if duration is not None and r.duration > duration * (1.0 + 1e-9) + 1e-12:
        raise TooShort(duration, r.duration)
    return r


def line_limits(dist: npt.ArrayLike, vmax: npt.ArrayLike, amax: npt.ArrayLike,
                jmax: npt.ArrayLike | None) -> tuple[float, float, float]:
    """(v, a, j) of s in [0, 1] for axes travelling `dist` on a line: the tightest axis's limits over its travel."""
    d = np.abs(np.asarray(dist, dtype=np.float64))
    moving = d > TINY  # an axis travelling less stays put (its share of the line would overflow the limits)
    if not moving.any():
        return 1.0, 1.0, math.inf
    n = d.size

    def tight(lim: npt.ArrayLike, name: str, allow_inf: bool = False) -> float:
        arr = _limit(name, lim, n, allow_inf)
        return float(np.min(arr[moving] / d[moving]))

    j = math.inf if jmax is None else tight(jmax, "max jerk", True)
    return tight(vmax, "max velocity"), tight(amax, "max acceleration"), j


def segment(p0: npt.ArrayLike, p1: npt.ArrayLike, vmax: npt.ArrayLike, amax: npt.ArrayLike, jmax: npt.ArrayLike,
            v0: npt.ArrayLike | None = None, v1: npt.ArrayLike | None = None,
            lo: npt.ArrayLike | None = None, hi: npt.ArrayLike | None = None) -> Ruck:
    """Axes from (p0, v0) to (p1, v1), accelerations zero at both ends, time-synchronised (all arrive at once),
    each within its limits and, when given, within [lo, hi]; raises ProfileError naming what failed."""
    a0 = np.asarray(p0, dtype=np.float64).reshape(-1)
    n = a0.size
    inp = ruckig.InputParameter(n)
    inp.current_position = _finite("start", a0, n).tolist()
    inp.target_position = _finite("target", p1, n).tolist()
    inp.current_velocity = _finite("start velocity", 0.0 if v0 is None else v0, n).tolist()
    inp.target_velocity = _finite("target velocity", 0.0 if v1 is None else v1, n).tolist()
    inp.max_velocity = _limit("max velocity", vmax, n).tolist()
    inp.max_acceleration = _limit("max acceleration", amax, n).tolist()
    inp.max_jerk = _limit("max jerk", jmax, n, allow_inf=True).tolist()
    inp.synchronization = ruckig.Synchronization.Time
    if lo is not None and hi is not None:
        inp.min_position = _finite("min position", lo, n).tolist()
        inp.max_position = _finite("max position", hi, n).tolist()
    return Ruck(_solve(inp, n, "segment"), n)


def brake(v0: npt.ArrayLike, a0: npt.ArrayLike, amax: npt.ArrayLike, jmax: npt.ArrayLike) -> tuple[Ruck, F]:
    """The fastest synchronised stop from velocities v0 (accelerations a0) within amax, jmax per axis.

    Returns the speed factor's trajectory (one DoF: position = integral of the factor, velocity = the factor
    from 1 to 0) and v0: axis i is at x0_i + v0_i p(t) with velocity v0_i v(t). Only a deceleration along v0
    is kept: the acceleration across v0 (the ramp keeps the direction of motion) and any speeding up are
    dropped at once, as a trapezoidal ramp drops all of it, so a stop never gets faster than where it began.
    """
    v = _finite("velocity", v0, np.asarray(v0).size)
    n = v.size
    acc = _finite("acceleration", a0, n)
    speed2 = float(v @ v)
    inp = ruckig.InputParameter(1)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.current_position = [0.0]
    inp.current_velocity = [1.0 if speed2 > 0 else 0.0]
    inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
    if speed2 > 0:
        s_a, s_j = line_limits(v, np.ones(n), amax, jmax)[1:]
        along = float(acc @ v) / speed2
        # A deceleration that could not be brought to zero (within the jerk) before the speed is would overshoot
        # into a reversal: keep at most sqrt(2 j) of it (speed factor 1).
        inp.current_acceleration = [float(np.clip(along, -min(s_a, math.sqrt(2.0 * s_j)), 0.0))]
    else:
        s_a, s_j = 1.0, math.inf
        inp.current_acceleration = [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.0], [s_a], [s_j]
    return Ruck(_solve(inp, 1, "brake"), 1), v


def shape(tau: npt.ArrayLike, f: float, scurve: bool) -> tuple[F, F, F]:
    """The firmware's normalised segment (position, d/dtau, d2/dtau2 at tau in [0, 1]) with ramps of a fraction
    f: trapezoid (constant acceleration) or S-curve (acceleration 1 - cos(2 pi u), zero at both ends)."""
    t = np.clip(np.asarray(tau, dtype=np.float64), 0.0, 1.0)
    V = 1.0 / (1.0 - f)
    acc, dec = t < f, t > 1.0 - f
    u_a, u_d = np.where(acc, t / f, 1.0), np.where(dec, (1.0 - t) / f, 1.0)

    def g(u: F) -> tuple[F, F, F]:
        if scurve:
            return (u - np.sin(TWO_PI * u) / TWO_PI, 0.5 * u * u + (np.cos(TWO_PI * u) - 1.0) / TWO_PI**2,
                    1.0 - np.cos(TWO_PI * u))
        return u, 0.5 * u * u, np.ones_like(u)

    (ga, Ga, dga), (gd, Gd, dgd) = g(u_a), g(u_d)
    s = np.where(acc, V * f * Ga, np.where(dec, 1.0 - V * f * Gd, V * f * 0.5 + V * (t - f)))
    vel = np.where(acc, V * ga, np.where(dec, V * gd, V))
    a = np.where(acc, V * dga / f, np.where(dec, -V * dgd / f, 0.0))
    return s, vel, a
