"""Synchronised motion profiles (trapezoidal, S-curve), stop ramps and trajectory checks: pure numpy.

Every motor of a synchronised move follows the same normalised shape s(tau), tau = t/T in [0, 1]:
x_i(t) = x0_i + D_i s(t/T). All motors therefore start together, arrive together at T, and move on a
straight line in cable space. The shape has an acceleration phase of a fraction f of T, a cruise and a
mirrored deceleration; during acceleration the normalised velocity is V g(u), u = tau/f, with
  trapezoid  g(u) = u                       (constant acceleration)
  S-curve    g(u) = u - sin(2 pi u)/(2 pi)  (acceleration 1 - cos(2 pi u): zero at both ends, finite jerk)
and V = 1/(1 - f) so that s(1) = 1. Peak values: velocity D V/T, acceleration c_a D V/(f T^2) with c_a =
1 (trapezoid) or 2 (S-curve), jerk (S-curve) 2 pi D V/(f^2 T^3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi
F_MIN = 1e-4  # smallest acceleration fraction considered


class ProfileError(ValueError):
    """A motion that the limits do not allow; the text says which motor and limit."""


def _g(u: F, scurve: bool) -> tuple[F, F, F]:
    """g, its integral G and its derivative g' on u in [0, 1]."""
    if scurve:
        g = u - np.sin(TWO_PI * u) / TWO_PI
        G = 0.5 * u * u + (np.cos(TWO_PI * u) - 1.0) / (TWO_PI * TWO_PI)
        dg = 1.0 - np.cos(TWO_PI * u)
    else:
        g, G, dg = u, 0.5 * u * u, np.ones_like(u)
    return g, G, dg


def shape(tau: npt.ArrayLike, f: float, scurve: bool) -> tuple[F, F, F]:
    """Normalised position, velocity (d/dtau) and acceleration (d2/dtau2) at tau (clipped to [0, 1])."""
    t = np.clip(np.asarray(tau, dtype=np.float64), 0.0, 1.0)
    V = 1.0 / (1.0 - f)
    acc = t < f
    dec = t > 1.0 - f
    u_a = np.where(acc, t / f, 1.0)
    u_d = np.where(dec, (1.0 - t) / f, 1.0)
    ga, Ga, dga = _g(u_a, scurve)
    gd, Gd, dgd = _g(u_d, scurve)
    s = np.where(acc, V * f * Ga, np.where(dec, 1.0 - V * f * Gd, V * f * 0.5 + V * (t - f)))
    v = np.where(acc, V * ga, np.where(dec, V * gd, V))
    a = np.where(acc, V * dga / f, np.where(dec, -V * dgd / f, 0.0))
    return s, v, a


def _needed_T(dist: F, vmax: F, amax: F, jmax: F | None, f: float, scurve: bool) -> float:
    """Shortest T for which every motor stays within its limits with acceleration fraction f."""
    V = 1.0 / (1.0 - f)
    ca = 2.0 if scurve else 1.0
    t_v = dist * V / vmax
    t_a = np.sqrt(ca * dist * V / (f * amax))
    T = np.maximum(t_v, t_a)
    if scurve and jmax is not None:
        T = np.maximum(T, np.cbrt(TWO_PI * dist * V / (f * f * jmax)))
    return float(T.max()) if T.size else 0.0


@dataclass(frozen=True)
class SyncProfile:
    """A synchronised point-to-point move in steps (floats), duration `T` s, acceleration fraction `f`."""

    start: F
    delta: F
    T: float
    f: float
    scurve: bool

    @property
    def target(self) -> F:
        return self.start + self.delta

    def sample(self, t: float | npt.ArrayLike) -> tuple[F, F, F]:
        """Position, velocity, acceleration of every motor at time(s) t; shape (..., n)."""
        tt = np.asarray(t, dtype=np.float64)
        if self.T <= 0.0:
            z = np.zeros(tt.shape + self.start.shape)
            return self.start + z, z, z
        s, v, a = shape(tt / self.T, self.f, self.scurve)
        s, v, a = s[..., None], v[..., None], a[..., None]
        return self.start + self.delta * s, self.delta * v / self.T, self.delta * a / self.T**2

    def peaks(self) -> tuple[F, F, F]:
        """Per-motor peak |velocity|, |acceleration|, |jerk| (exact, from the closed form)."""
        d = np.abs(self.delta)
        if self.T <= 0.0:
            z = np.zeros_like(d)
            return z, z, z
        V = 1.0 / (1.0 - self.f)
        ca = 2.0 if self.scurve else 1.0
        jerk = TWO_PI * d * V / (self.f**2 * self.T**3) if self.scurve else np.full_like(d, np.inf)
        return d * V / self.T, ca * d * V / (self.f * self.T**2), jerk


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
    jm = None if jmax is None else np.asarray(jmax, dtype=np.float64)
    if not (np.isfinite(D).all() and (vm > 0).all() and (am > 0).all()):
        raise ProfileError("profile inputs must be finite and the limits positive")
    dist = np.abs(D)
    if dist.max(initial=0.0) == 0.0:  # nothing to travel: stand still for the requested time
        return SyncProfile(x0, D, float(duration or 0.0), 0.5, scurve)
    # T(f) is the max of a term rising in f (velocity) and terms falling in f (acceleration, jerk), so it
    # is unimodal on (0, 0.5]: golden-section search.
    lo, hi = F_MIN, 0.5
    gr = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(80):
        a = hi - gr * (hi - lo)
        b = lo + gr * (hi - lo)
        if _needed_T(dist, vm, am, jm, a, scurve) < _needed_T(dist, vm, am, jm, b, scurve):
            hi = b
        else:
            lo = a
    f_best = 0.5 * (lo + hi)
    t_min = _needed_T(dist, vm, am, jm, f_best, scurve) * (1.0 + 1e-9)
    if duration is None:
        return SyncProfile(x0, D, t_min, f_best, scurve)
    if duration < t_min * (1.0 - 1e-9):
        k = int(np.argmax(dist / vm))
        who = names[k] if names else f"motor {k}"
        raise ProfileError(
            f"duration {duration:.4f} s is too short: the limits need at least {t_min:.4f} s "
            f"({who} travels {dist[k]:.0f} steps)"
        )
    # Longer than necessary: the largest acceleration fraction the velocity limits allow (gentlest ramps).
    f = min(0.5, float(np.min(1.0 - dist / (vm * duration))))
    f = max(f, F_MIN)
    if _needed_T(dist, vm, am, jm, f, scurve) > duration * (1.0 + 1e-9):
        f = f_best
    return SyncProfile(x0, D, float(duration), f, scurve)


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
