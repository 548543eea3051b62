"""The true robot's section frames: `robot_model.model.section_frames` with its elementwise part on plain floats."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from services.robot_model import model as m
from services.robot_model.robot import N_SECTIONS, FloatArray, RobotModel

_PI = float(np.pi)
_TWO_PI = 2.0 * np.pi
_EPS = float(np.finfo(np.float64).eps)  # np.sinc's stand-in for 0


def _sinc(x: float) -> float:
    """np.sinc on one float64: pi x, eps for 0, sin(y) / y."""
    y = _PI * x
    if y == 0.0:
        y = _EPS
    return math.sin(y) / y


class SectionFrames:
    """`m.section_frames(model, alpha)`, bit for bit (tests/test_sim_exact.py), at a fraction of its cost.

    The simulator computes the true shape's frames for every new motor state: numpy's per-call cost on (1, 4)
    arrays was most of it. Each local transform `Rz(theta) A(alpha) Rz(-theta)` is `m._fill`'s expressions in
    its order on the same floats (libm's cos and sin are numpy's float64 ones; np.sinc written out); the chain
    of products stays numpy's matmul. Angles it would refuse go to `m.section_frames` itself, for its error.
    """

    def __init__(self, model: RobotModel) -> None:
        self.model = model
        self.S = [float(v) for v in model.S]
        self.d = [float(v) for v in model.d]
        self.ct = [float(v) for v in np.cos(model.theta)]  # as _section_transforms: numpy's cos of theta
        self.st = [float(v) for v in np.sin(model.theta)]
        self.limit = [float(v) + m.LIMIT_TOL_RAD for v in model.limit]

    def __call__(self, alpha: npt.ArrayLike) -> list[FloatArray]:
        a = np.asarray(alpha, dtype=np.float64)
        if a.shape != (N_SECTIONS,) or not np.isfinite(a).all():
            return m.section_frames(self.model, a)  # raises its own error
        af = a.tolist()
        if any(abs(v) > lim for v, lim in zip(af, self.limit, strict=True)):
            return m.section_frames(self.model, a)
        frames, acc = [], np.eye(4)
        for i in range(N_SECTIONS):
            x, S, d, ct, st = af[i], self.S[i], self.d[i], self.ct[i], self.st[i]
            c, s = math.cos(x), math.sin(x)
            h = _sinc(x / _TWO_PI)
            g1 = 0.5 * x * h * h
            g2 = _sinc(x / _PI)
            u = S * g1 + d * s
            w = S * g2 + d * c
            T = np.array([
                [ct * ct * c + st * st * 1.0, ct * st * (c - 1.0), ct * s, ct * u],
                [ct * st * (c - 1.0), st * st * c + ct * ct * 1.0, st * s, st * u],
                [-ct * s, -st * s, c, w],
                [0.0, 0.0, 0.0, 1.0],
            ])
            acc = acc @ T
            frames.append(acc.copy())
        return frames
