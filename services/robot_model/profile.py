"""Time scaling shared by every planner: trapezoid and S-curve ramps, fastest within limits, synchronised axes.

A move of one or several axes follows one path parameter s(t) rising from 0 to 1 over T s, x_i(t) =
x0_i + D_i s(t): all axes start together, arrive together and stay on a straight line. s has an acceleration
phase of a fraction f of T, a cruise and a mirrored deceleration; with tau = t/T and u = tau/f the normalised
velocity during acceleration is V g(u),
  trapezoid  g(u) = u                       (constant acceleration)
  S-curve    g(u) = u - sin(2 pi u)/(2 pi)  (acceleration 1 - cos(2 pi u): zero at both ends, finite jerk)
and V = 1/(1 - f) so that s(1) = 1. Peak values of s: velocity V/T, acceleration c_a V/(f T^2) with c_a = 1
(trapezoid) or 2 (S-curve), jerk (S-curve) 2 pi V/(f^2 T^3).

Axes with travels D_i and limits v_i, a_i, j_i constrain s only through A = max D_i/v_i (s), B = max D_i/a_i
(s^2) and C = max D_i/j_i (s^3) (`sync_times`): the shortest T for a given f is max(V A, sqrt(c_a V B/f),
cbrt(2 pi V C/f^2)), the same for one axis as for many.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F = npt.NDArray[np.float64]
TWO_PI = 2.0 * math.pi
F_MIN = 1e-4  # smallest acceleration fraction the S-curve search and a stretched move consider
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class TooShort(ValueError):
    """A requested duration below what the limits allow; `t_min` is the shortest one they do."""

    def __init__(self, duration: float, t_min: float) -> None:
        super().__init__(f"duration {duration:.4f} s is too short: the limits need at least {t_min:.4f} s")
        self.duration = duration
        self.t_min = t_min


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


@dataclass(frozen=True)
class Scaling:
    """s(t) from 0 to 1 over `T` s with ramps of a fraction `f` of T, trapezoidal or S-curve."""

    T: float
    f: float
    scurve: bool = False

    def sample(self, t: float | npt.ArrayLike) -> tuple[F, F, F]:
        """s, ds/dt and d2s/dt2 at time(s) t; a zero-length scaling is already at its end."""
        tt = np.asarray(t, dtype=np.float64)
        if self.T <= 0.0:
            z = np.zeros(tt.shape)
            return z + 1.0, z, z
        s, v, a = shape(tt / self.T, self.f, self.scurve)
        return s, v / self.T, a / self.T**2

    def peaks(self) -> tuple[float, float, float]:
        """Peak |ds/dt|, |d2s/dt2|, |d3s/dt3| (exact, from the closed form; jerk inf for the trapezoid)."""
        if self.T <= 0.0:
            return 0.0, 0.0, 0.0
        V = 1.0 / (1.0 - self.f)
        ca = 2.0 if self.scurve else 1.0
        jerk = TWO_PI * V / (self.f**2 * self.T**3) if self.scurve else math.inf
        return V / self.T, ca * V / (self.f * self.T**2), jerk

    def slowed(self, T: float) -> Scaling:
        """The same shape played over T >= self.T s: every peak falls, so every limit still holds."""
        return Scaling(float(T), self.f, self.scurve)


def sync_times(
    dist: npt.ArrayLike, vmax: npt.ArrayLike, amax: npt.ArrayLike, jmax: npt.ArrayLike | None = None
) -> tuple[float, float, float | None]:
    """A, B, C of axes travelling |dist| within vmax, amax (and jmax): what constrains their common s."""
    d = np.abs(np.asarray(dist, dtype=np.float64))
    A = float(np.max(d / np.asarray(vmax, dtype=np.float64), initial=0.0))
    B = float(np.max(d / np.asarray(amax, dtype=np.float64), initial=0.0))
    C = None if jmax is None else float(np.max(d / np.asarray(jmax, dtype=np.float64), initial=0.0))
    return A, B, C


def needed_T(A: float, B: float, C: float | None, f: float, scurve: bool) -> float:
    """Shortest T for which every axis stays within its limits with acceleration fraction f."""
    V = 1.0 / (1.0 - f)
    ca = 2.0 if scurve else 1.0
    T = max(V * A, math.sqrt(ca * V * B / f))
    if scurve and C is not None:
        T = max(T, math.cbrt(TWO_PI * V * C / (f * f)))
    return T


def fastest(A: float, B: float, C: float | None = None, scurve: bool = False) -> Scaling:
    """The shortest scaling within the limits that `sync_times` summarised."""
    if A <= 0.0 and B <= 0.0 and not C:
        return Scaling(0.0, 0.5, scurve)
    if not scurve or C is None:
        # Velocity and acceleration bounds meet where V A = sqrt(c_a V B/f): f = c_a B/(A^2 + c_a B), capped at
        # 0.5 (then the move is triangular, too short to reach the velocity limit).
        ca = 2.0 if scurve else 1.0
        f = min(0.5, max(ca * B / (A * A + ca * B), 1e-12))
        return Scaling(needed_T(A, B, C, f, scurve), f, scurve)
    # T(f) is the max of a term rising in f (velocity) and terms falling in f (acceleration, jerk), so it is
    # unimodal on (0, 0.5]: golden-section search.
    lo, hi = F_MIN, 0.5
    for _ in range(80):
        a = hi - _GOLDEN * (hi - lo)
        b = lo + _GOLDEN * (hi - lo)
        if needed_T(A, B, C, a, scurve) < needed_T(A, B, C, b, scurve):
            hi = b
        else:
            lo = a
    f = 0.5 * (lo + hi)
    return Scaling(needed_T(A, B, C, f, scurve), f, scurve)


def lasting(
    duration: float, A: float, B: float, C: float | None = None, scurve: bool = False, margin: float = 0.0
) -> Scaling:
    """A scaling of exactly `duration` s within the limits, with the gentlest ramps the velocity limits allow.

    The fastest one is stretched by 1 + margin first; raises TooShort when duration is below that.
    """
    best = fastest(A, B, C, scurve)
    t_min = best.T * (1.0 + margin)
    if duration < t_min * (1.0 - 1e-9):
        raise TooShort(duration, t_min)
    if A <= 0.0 and B <= 0.0:
        return best.slowed(duration)
    # The largest f whose cruise velocity V/duration stays within the velocity limits; never below F_MIN.
    f = max(min(0.5, 1.0 - A / duration), F_MIN)
    if needed_T(A, B, C, f, scurve) > duration * (1.0 + 1e-9):
        f = best.f
    return Scaling(float(duration), f, scurve)
