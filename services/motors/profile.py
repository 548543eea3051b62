"""Synchronised motor moves in steps on the shared time scaling, stop ramps and trajectory checks: pure numpy.

Every motor of a synchronised move follows the same path parameter s(t) (services/robot_model/profile.py):
x_i(t) = x0_i + D_i s(t), so all motors start together, arrive together at T and move on a straight line in
cable space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model.profile import Scaling, TooShort, fastest, lasting, sync_times

F = npt.NDArray[np.float64]
# The fastest move is stretched by this much so that rounding never puts a peak a hair over its limit.
T_MARGIN = 1e-9


class ProfileError(ValueError):
    """A motion that the limits do not allow; the text says which motor and limit."""


@dataclass(frozen=True)
class SyncProfile:
    """A synchronised point-to-point move in steps (floats): `delta` scaled by `scaling`."""

    start: F
    delta: F
    scaling: Scaling

    @property
    def T(self) -> float:
        return self.scaling.T

    @property
    def target(self) -> F:
        return self.start + self.delta

    def sample(self, t: float | npt.ArrayLike) -> tuple[F, F, F]:
        """Position, velocity, acceleration of every motor at time(s) t; shape (..., n)."""
        s, v, a = self.scaling.sample(t)
        s, v, a = s[..., None], v[..., None], a[..., None]
        return self.start + self.delta * s, self.delta * v, self.delta * a

    def peaks(self) -> tuple[F, F, F]:
        """Per-motor peak |velocity|, |acceleration|, |jerk| (exact, from the closed form)."""
        d = np.abs(self.delta)
        pv, pa, pj = self.scaling.peaks()
        return d * pv, d * pa, (d * pj if np.isfinite(pj) else np.full_like(d, np.inf))


def plan_sync(
    start: npt.ArrayLike, target: npt.ArrayLike, vmax: npt.ArrayLike, amax: npt.ArrayLike,
    jmax: npt.ArrayLike | None = None, scurve: bool = False, duration: float | None = None,
    names: list[str] | None = None,
) -> SyncProfile:
    """The fastest synchronised move within the limits, or one lasting exactly `duration` s.

    Raises ProfileError when `duration` is shorter than the limits allow, naming the limiting motor.
    """
    x0 = np.asarray(start, dtype=np.float64)
    D = np.asarray(target, dtype=np.float64) - x0
    vm, am = np.asarray(vmax, dtype=np.float64), np.asarray(amax, dtype=np.float64)
    if not (np.isfinite(D).all() and (vm > 0).all() and (am > 0).all()):
        raise ProfileError("profile inputs must be finite and the limits positive")
    dist = np.abs(D)
    if dist.max(initial=0.0) == 0.0:  # nothing to travel: stand still for the requested time
        return SyncProfile(x0, D, Scaling(float(duration or 0.0), 0.5, scurve))
    limits = sync_times(dist, vm, am, jmax)
    if duration is None:
        best = fastest(*limits, scurve)
        return SyncProfile(x0, D, best.slowed(best.T * (1.0 + T_MARGIN)))
    try:
        return SyncProfile(x0, D, lasting(float(duration), *limits, scurve, margin=T_MARGIN))
    except TooShort as exc:
        k = int(np.argmax(dist / vm))
        who = names[k] if names else f"motor {k}"
        raise ProfileError(f"{exc} ({who} travels {dist[k]:.0f} steps)") from exc


@dataclass(frozen=True)
class Decel:
    """A synchronised stop from velocities v0 (steps/s): every velocity falls linearly to 0 in T s."""

    start: F
    v0: F
    T: float

    @classmethod
    def plan(cls, start: npt.ArrayLike, v0: npt.ArrayLike, amax: npt.ArrayLike) -> Decel:
        x0 = np.asarray(start, dtype=np.float64)
        v = np.asarray(v0, dtype=np.float64)
        T = float(np.max(np.abs(v) / np.asarray(amax, dtype=np.float64), initial=0.0))
        return cls(x0, v, T)

    @property
    def target(self) -> F:
        return self.start + 0.5 * self.v0 * self.T

    def sample(self, t: float) -> tuple[F, F]:
        if t >= self.T or self.T <= 0.0:
            return self.target, np.zeros_like(self.v0)
        return self.start + self.v0 * (t - 0.5 * t * t / self.T), self.v0 * (1.0 - t / self.T)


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
