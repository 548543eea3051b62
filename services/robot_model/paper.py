"""The paper's polynomial fits (eqs. 25, 27, 46, 47) refitted from the exact model, and their errors."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.robot_model import model as m
from services.robot_model import series
from services.robot_model.robot import FloatArray, RobotModel

# Monomials x^i y^j of eq. (47) in the paper's order: 1, x, y, x^2, xy, y^2, x^3, ...
EQ47_TERMS: tuple[tuple[int, int], ...] = tuple((n - j, j) for n in range(6) for j in range(n + 1))
# x, y are scaled before the 2-D fit so the 21-column design matrix is well conditioned.
_SX, _SY = 100.0, 50.0


@dataclass(frozen=True)
class PaperFits:
    """Coefficients, highest power first for the 1-D fits (numpy.polyfit order)."""

    p25: FloatArray  # dl2 = f(dl1), degree 8 (mm -> mm)
    p27: FloatArray  # dl0 = f(dl1), degree 9 (mm -> mm)
    p46: FloatArray  # alpha2 = f(y), degree 9 (mm -> rad)
    p47: FloatArray  # alpha1 = f(x, y), degree 5, unscaled coefficients of EQ47_TERMS (p30..p50)
    fit_range_rad: tuple[float, float]


# ------------------------------------------------------------------ exact relations (eqs. 23, 24, 26, 44)
def _r1(model: RobotModel) -> float:
    return float(model.lever[model.pairs[0, 0], 0])


def dl1_exact(model: RobotModel, a1: FloatArray) -> FloatArray:
    """Eq. (23): change of cable 1's length, mm."""
    S = model.S[0]
    return np.asarray(S * np.sinc(a1 / (2 * np.pi)) - 2 * _r1(model) * np.sin(a1 / 2) - S)


def dl2_exact(model: RobotModel, a1: FloatArray) -> FloatArray:
    """Eq. (24)."""
    S = model.S[0]
    return np.asarray(S * np.sinc(a1 / (2 * np.pi)) + 2 * _r1(model) * np.sin(a1 / 2) - S)


def dl0_exact(model: RobotModel, a1: FloatArray) -> FloatArray:
    """Eq. (26): chord of section 1 minus S."""
    S = model.S[0]
    return np.asarray(S * np.sinc(a1 / (2 * np.pi)) - S)


def y_exact(model: RobotModel, a2: FloatArray) -> FloatArray:
    """Eq. (44)."""
    return np.asarray(model.S[1] * m.g1(a2) + model.d[1] * np.sin(a2))


# ------------------------------------------------------------------ fitting
def _polyfit(x: FloatArray, y: FloatArray, deg: int) -> FloatArray:
    with warnings.catch_warnings():
        # Degree 8-9 polynomials are what the paper uses; numpy's conditioning warning is the point.
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        return np.asarray(np.polyfit(x, y, deg))


def _design47(x: FloatArray, y: FloatArray) -> FloatArray:
    xs, ys = x / _SX, y / _SY
    return np.stack([xs**i * ys**j for i, j in EQ47_TERMS], axis=-1)


def fit_paper(model: RobotModel, samples: int = 400) -> PaperFits:
    """Refit the paper's polynomials from the exact model over 0..85 deg, as the paper does."""
    lo, hi = 0.0, float(min(model.limit[0], model.limit[1]))
    a = np.linspace(lo, hi, samples)
    p25 = _polyfit(dl1_exact(model, a), dl2_exact(model, a), 8)
    p27 = _polyfit(dl1_exact(model, a), dl0_exact(model, a), 9)
    p46 = _polyfit(y_exact(model, a), a, 9)
    g = np.linspace(lo, hi, max(20, samples // 8))
    A1, A2 = (v.ravel() for v in np.meshgrid(g, g))
    P = series.series_fk(model, np.column_stack([A1, A2]))
    coef = np.linalg.lstsq(_design47(P[:, 0], P[:, 1]), A1, rcond=None)[0]
    scale = np.array([_SX**i * _SY**j for i, j in EQ47_TERMS])
    return PaperFits(p25, p27, p46, coef / scale, (lo, hi))


def eval_alpha1(fits: PaperFits, x: FloatArray, y: FloatArray) -> FloatArray:
    """Eq. (47)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    scale = np.array([_SX**i * _SY**j for i, j in EQ47_TERMS])
    return np.asarray(_design47(x, y) @ (fits.p47 * scale))


def paper_ik(fits: PaperFits, xyz: FloatArray) -> FloatArray:
    """Series-unit IK the paper's way: alpha2 from eq. (46), alpha1 from eq. (47); (N,2) rad."""
    p = np.atleast_2d(np.asarray(xyz, dtype=np.float64))
    return np.column_stack([eval_alpha1(fits, p[:, 0], p[:, 1]), np.polyval(fits.p46, p[:, 1])])


# ------------------------------------------------------------------ errors
def _stats(err: FloatArray) -> dict[str, float]:
    e = np.abs(np.asarray(err))
    return {"max": float(e.max()), "rms": float(np.sqrt(np.mean(e * e)))}


def fit_errors(model: RobotModel, fits: PaperFits, samples: int = 2001) -> dict[str, Any]:
    """Error of each fit against the exact solution, inside 0..85 deg and outside (negative angles)."""
    lim = float(min(model.limit[0], model.limit[1]))
    out: dict[str, Any] = {}
    for name, rng in (("fitted_0_to_85", (0.0, lim)), ("outside_-85_to_0", (-lim, 0.0))):
        a = np.linspace(*rng, samples)
        dl1 = dl1_exact(model, a)
        r: dict[str, Any] = {
            "eq25_dl2_mm": _stats(np.polyval(fits.p25, dl1) - dl2_exact(model, a)),
            "eq27_dl0_mm": _stats(np.polyval(fits.p27, dl1) - dl0_exact(model, a)),
            "eq46_alpha2_rad": _stats(np.polyval(fits.p46, y_exact(model, a)) - a),
        }
        g = np.linspace(*rng, 81)
        A = np.column_stack([v.ravel() for v in np.meshgrid(g, g)])
        if name.startswith("outside"):
            # Any configuration with a negative angle lies outside the fitted quadrant.
            gg = np.linspace(-lim, lim, 161)
            A = np.column_stack([v.ravel() for v in np.meshgrid(gg, gg)])
            A = A[(A < 0).any(axis=1)]
        P = series.series_fk(model, A)
        fitted = paper_ik(fits, P)
        r["eq47_alpha1_rad"] = _stats(fitted[:, 0] - A[:, 0])
        inside = np.clip(fitted, -model.limit[:2], model.limit[:2])
        r["eq46_47_tip_mm"] = _stats(np.linalg.norm(series.series_fk(model, inside) - P, axis=1))
        exact = series.ik_series(model, P)
        r["exact_ik_tip_mm"] = _stats(exact.residual_mm)
        r["exact_ik_alpha_rad"] = _stats(exact.alpha - A)
        out[name] = r
    return out


def implied_cable_radius(l1_min: float, l2_max: float, model: RobotModel) -> dict[str, float]:
    """Solve the paper's eqs. (35), (36) for (alpha, r) from its stated l1 min and l2 max.

    The sum l1 + l2 fixes alpha (r cancels), the difference then gives r. Used only to explain the
    paper's sec. 3.3 cable numbers; the model keeps the stated r = 15 mm.
    """
    S, d = float(model.S[0]), float(model.d[0])
    chord = (l1_min + l2_max - 2 * d) / 2  # = 2 (S/alpha) sin(alpha/2)
    lo, hi = 1e-6, math.pi
    for _ in range(200):  # chord/S = sinc(alpha/2) is decreasing in alpha
        mid = 0.5 * (lo + hi)
        if S * math.sin(mid / 2) / (mid / 2) > chord:
            lo = mid
        else:
            hi = mid
    alpha = 0.5 * (lo + hi)
    r = (l2_max - l1_min) / (4 * math.sin(alpha / 2))
    return {"alpha_deg": math.degrees(alpha), "radius_mm": r}
