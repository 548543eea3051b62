"""Cable lengths to section angles for the simulator: `robot_model.model.cable_fk`'s arithmetic on plain floats."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from services.robot_model import model as m
from services.robot_model.robot import N_CABLES, N_SECTIONS, FloatArray, RobotModel

_TWO_PI = 2.0 * np.pi
_EPS = float(np.finfo(np.float64).eps)  # np.sinc's stand-in for 0


class CableFk:
    """`m.cable_fk(model, L, tol_mm).alpha`, bit for bit (tests/test_sim_rest.py), in a tenth of the time.

    The simulator solves it twice per motor state (the true shape, the model's): numpy's per-call cost on
    (8, 4) arrays was most of it. The same operations in the same order on the same floats: elementwise
    IEEE arithmetic, libm's sin (numpy's float64 sin), numpy's own arcsin, numpy's summation order. Lengths
    it would refuse go to `m.cable_fk` itself, for its exact error.
    """

    def __init__(self, model: RobotModel) -> None:
        self.model = model
        self.S = [float(v) for v in model.S]
        self.d = [float(v) for v in model.d]
        self.lever = [[float(v) for v in row] for row in model.lever]
        self.mask = [[bool(v) for v in row] for row in model.mask]
        self.pairs = [(int(a), int(b)) for a, b in model.pairs]
        self.limit = [float(v) + m.LIMIT_TOL_RAD for v in model.limit]

    def alpha(self, lengths: npt.ArrayLike, tol_mm: float) -> FloatArray:
        L = np.asarray(lengths, dtype=np.float64)
        if L.shape != (N_CABLES,) or not (np.isfinite(L).all() and math.isfinite(tol_mm) and tol_mm > 0):
            return m.cable_fk(self.model, L, tol_mm).alpha  # raises its own error
        Lf = L.tolist()
        S, d, lever, mask = self.S, self.d, self.lever, self.mask
        cols: list[list[float]] = []  # contributions of each solved section to each cable
        alpha = [0.0] * N_SECTIONS
        for j in range(N_SECTIONS):
            ia, ib = self.pairs[j]
            ra, rb = Lf[ia] - _below(cols, ia), Lf[ib] - _below(cols, ib)
            sin_half = (ra - rb) / (2.0 * (lever[ib][j] - lever[ia][j]))
            if abs(sin_half) > 1.0:
                return m.cable_fk(self.model, L, tol_mm).alpha
            aj = 2.0 * float(np.arcsin(sin_half))
            if abs(aj) > self.limit[j]:
                return m.cable_fk(self.model, L, tol_mm).alpha
            alpha[j] = aj
            # _contrib's column j: S sinc(a / 2pi) - lever 2 sin(a / 2) + d, zero where a cable does not pass.
            y = np.pi * (aj / _TWO_PI)
            if y == 0.0:
                y = _EPS
            arc, sh = S[j] * (math.sin(y) / y), 2.0 * math.sin(aj / 2.0)
            col = [(arc - lever[i][j] * sh) + d[j] if mask[i][j] else 0.0 for i in range(N_CABLES)]
            cols.append(col)
            if abs((ra + rb) - (col[ia] + col[ib])) > tol_mm:
                return m.cable_fk(self.model, L, tol_mm).alpha
        return np.array(alpha)


def _below(cols: list[list[float]], i: int) -> float:
    """Cable i's length in the sections solved so far, summed in the order numpy's `[:, :j].sum(axis=1)` does on
    that strided view (base section first, one at a time)."""
    total = 0.0
    for c in cols:
        total += c[i]
    return total
