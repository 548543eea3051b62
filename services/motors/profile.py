"""Synchronised motor moves and stop ramps in steps from Ruckig (services/robot_model/profile.py), trajectory checks.

A synchronised move is Ruckig's time-optimal, jerk-limited profile of one path parameter s(t) from 0 to 1
with the tightest motor's limits over its travel: x_i(t) = x0_i + D_i s(t), so all motors start together,
arrive together and move on a straight line in cable space (Ruckig's phase synchronisation). A stop ramp is
Ruckig's velocity interface on the common speed factor: every motor keeps its share of the motion and
reaches rest within its own acceleration and jerk limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model.profile import ProfileError as RuckigInputError
from services.robot_model.profile import Ruck, TooShort, brake, line, line_limits

F = npt.NDArray[np.float64]


class ProfileError(ValueError):
    """A motion that the limits do not allow; the text says which motor and limit."""


@dataclass(frozen=True)
class SyncProfile:
    """A synchronised point-to-point move in steps (floats): `delta` scaled by s(t) of `scaling` (0..1)."""

    start: F
    delta: F
    scaling: Ruck
    jerk_limited: bool = True

    @property
    def T(self) -> float:
        return self.scaling.duration

    @property
    def target(self) -> F:
        return self.start + self.delta

    def sample(self, t: float | npt.ArrayLike) -> tuple[F, F, F]:
        """Position, velocity, acceleration of every motor at time(s) t; shape (..., n)."""
        s, v, a = self.scaling.sample(t)
        s = np.clip(s, 0.0, 1.0)  # Ruckig's rounding can pass the end by ~1e-13 of the travel
        return self.start + self.delta * s, self.delta * v, self.delta * a

    def at(self, t: float) -> F:
        """The position only, for the control loop's one sample per cycle."""
        s = min(max(self.scaling.traj.at_time(min(max(t, 0.0), self.T))[0][0], 0.0), 1.0)
        return self.start + self.delta * s

    def peaks(self) -> tuple[F, F, F]:
        """Per-motor peak |velocity|, |acceleration|, |jerk| (exact, from Ruckig's profile; jerk inf when the
        move is acceleration-limited only)."""
        d = np.abs(self.delta)
        pv, pa, pj = (float(x[0]) for x in self.scaling.peaks())
        return d * pv, d * pa, (d * pj if self.jerk_limited else np.where(d > 0, math.inf, 0.0))


def plan_sync(
    start: npt.ArrayLike, target: npt.ArrayLike, vmax: npt.ArrayLike, amax: npt.ArrayLike,
    jmax: npt.ArrayLike | None = None, scurve: bool = False, duration: float | None = None,
    names: list[str] | None = None,
) -> SyncProfile:
    """The fastest synchronised move within the limits, or one lasting exactly `duration` s.

    `scurve`: jerk-limited by jmax (Ruckig's 7-phase profile); else acceleration-limited (trapezoid). Raises
    ProfileError when `duration` is shorter than the limits allow, naming the limiting motor.
    """
    x0 = np.asarray(start, dtype=np.float64)
    D = np.asarray(target, dtype=np.float64) - x0
    vm, am = np.asarray(vmax, dtype=np.float64), np.asarray(amax, dtype=np.float64)
    if not (np.isfinite(D).all() and (vm > 0).all() and (am > 0).all()):
        raise ProfileError("profile inputs must be finite and the limits positive")
    jerk = scurve and jmax is not None
    dist = np.abs(D)
    try:
        if dist.max(initial=0.0) == 0.0:  # nothing to travel: stand still for the requested time
            return SyncProfile(x0, D, line(0.0, 1.0, 1.0, math.inf, duration), jerk)
        v, a, j = line_limits(dist, vm, am, jmax if jerk else None)
        return SyncProfile(x0, D, line(1.0, v, a, j, duration), jerk)
    except TooShort as exc:
        k = int(np.argmax(dist / vm))
        who = names[k] if names else f"motor {k}"
        raise ProfileError(f"{exc} ({who} travels {dist[k]:.0f} steps)") from exc
    except RuckigInputError as exc:
        raise ProfileError(str(exc)) from exc


@dataclass(frozen=True)
class Decel:
    """A synchronised stop from velocities v0 (steps/s): x0 + v0 p(t), the speed factor from 1 to 0 (Ruckig)."""

    start: F
    v0: F
    ramp: Ruck

    @classmethod
    def plan(cls, start: npt.ArrayLike, v0: npt.ArrayLike, amax: npt.ArrayLike,
             jmax: npt.ArrayLike | None = None, a0: npt.ArrayLike | None = None) -> Decel:
        x0 = np.asarray(start, dtype=np.float64)
        v = np.asarray(v0, dtype=np.float64)
        acc = np.zeros_like(v) if a0 is None else np.asarray(a0, dtype=np.float64)
        ramp, _ = brake(v, acc, amax, math.inf if jmax is None else jmax)
        return cls(x0, v, ramp)

    @property
    def T(self) -> float:
        return self.ramp.duration

    @property
    def target(self) -> F:
        return self.start + self.v0 * float(self.ramp.traj.at_time(self.T)[0][0])

    def sample(self, t: float) -> tuple[F, F]:
        p, v, _ = self.ramp.traj.at_time(min(max(t, 0.0), self.T))
        return self.start + self.v0 * p[0], self.v0 * v[0]


@dataclass(frozen=True)
class Track:
    """Piecewise-linear interpolation of time-stamped setpoints (steps); t = 0 is the first point."""

    t: F  # (n,)
    x: F  # (n, motors)

    @property
    def T(self) -> float:
        return float(self.t[-1])

    @property
    def target(self) -> F:
        return np.asarray(self.x[-1])

    def sample(self, t: float) -> F:
        if t >= self.t[-1]:
            return np.asarray(self.x[-1])
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        k = max(0, min(k, len(self.t) - 2))
        w = (t - self.t[k]) / (self.t[k + 1] - self.t[k])
        return np.asarray(self.x[k] + w * (self.x[k + 1] - self.x[k]))


def check_track(
    t: F, x: F, vmax: F, amax: F, slack: float, names: list[str], mm_per_step: F, min_dt: float = 1e-4,
) -> None:
    """Reject setpoints that a motor cannot follow: non-increasing times, speed or acceleration too high.

    The motors start and end at rest: the acceleration check includes the step from rest into the first
    segment and from the last segment back to rest. `x` in steps; `vmax`, `amax` in steps/s, steps/s^2.
    """
    if len(t) < 2:
        return
    dt = np.diff(t)
    if (dt < min_dt).any():
        k = int(np.argmax(dt < min_dt))
        raise ProfileError(f"setpoint {k + 1}: t_s must increase by at least {min_dt} s (got {dt[k]:.6f})")
    v = np.diff(x, axis=0) / dt[:, None]
    over_v = np.abs(v) > vmax[None, :] * (1.0 + slack)
    if over_v.any():
        k, i = (int(a) for a in np.argwhere(over_v)[0])
        raise ProfileError(
            f"setpoints {k}->{k + 1}: {names[i]} would move at {abs(v[k, i]) * mm_per_step[i]:.2f} mm/s, "
            f"limit {vmax[i] * mm_per_step[i]:.2f} mm/s"
        )
    zero = np.zeros((1, x.shape[1]))
    vv = np.concatenate([zero, v, zero])
    # Velocity changes at each setpoint, over the mean of the adjacent segment durations.
    h = np.concatenate([[dt[0]], dt, [dt[-1]]])
    span = 0.5 * (h[:-1] + h[1:])
    acc = np.diff(vv, axis=0) / span[:, None]
    over_a = np.abs(acc) > amax[None, :] * (1.0 + slack)
    if over_a.any():
        k, i = (int(a) for a in np.argwhere(over_a)[0])
        raise ProfileError(
            f"setpoint {k}: {names[i]} would accelerate at {abs(acc[k, i]) * mm_per_step[i]:.1f} mm/s^2, "
            f"limit {amax[i] * mm_per_step[i]:.1f} mm/s^2 (starts and ends at rest)"
        )
