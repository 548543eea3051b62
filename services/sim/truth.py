"""The simulated robot's true shape: the kinematic model plus a configurable, paper-sized model error."""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np
import numpy.typing as npt

from services.robot_model import model as m
from services.robot_model.robot import N_CABLES, N_SECTIONS, RobotModel
from services.station import geometry as g
from services.station.geometry import FloatArray

from .cables import CableFk
from .frames import SectionFrames

# Gravity in the robot base frame: base y points down (configs/station.toml, [stage]).
GRAVITY_BASE = np.array([0.0, 1.0, 0.0])
# Backbone samples per section whose centroid the sag acts on.
SAG_SAMPLES = 4


class ModelError(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """How reality departs from the constant-curvature model (paper sec. 4.1: up to about 1 mm).

    pretension_mm: each cable's effective length offset from pretension (the sheets deform before
    any command, paper sec. 4.1). bend_gain: the sheets bend this fraction more than the model says
    (the paper's x, y come out larger than theory). sag_rad_per_m: the whole arm droops about the
    base by this angle per metre of horizontal lever of the backbone's centroid (gravity).
    """

    pretension_mm: Annotated[list[Annotated[float, msgspec.Meta(ge=-2.0, le=2.0)]],
                             msgspec.Meta(min_length=N_CABLES, max_length=N_CABLES)] = msgspec.field(
        default_factory=lambda: [0.01, -0.01, 0.01, -0.01, -0.01, 0.01, -0.01, 0.01]
    )
    bend_gain: Annotated[float, msgspec.Meta(ge=-0.1, le=0.1)] = 0.004
    sag_rad_per_m: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.012


class TrueRobot:
    """Cable lengths in, true tip pose (robot base frame) out; the model's own answer alongside."""

    def __init__(self, model: RobotModel, err: ModelError) -> None:
        self.model = model
        self.err = err
        self._pre = np.asarray(err.pretension_mm, dtype=np.float64)
        self.cable_fk = CableFk(model)  # m.cable_fk's angles, bit for bit, at a tenth of its cost
        self.frames = SectionFrames(model)  # m.section_frames, bit for bit
        # centroid's sample fractions and their arc lengths, (t * S) as its expression multiplied them, once.
        self._t = np.arange(1, SAG_SAMPLES + 1) / SAG_SAMPLES
        self._tS = self._t[None, :] * model.S[:, None]

    def true_alpha(self, cable_mm: npt.ArrayLike) -> FloatArray:
        """Angles the real sheets take: cable FK of the pretension-shifted lengths, scaled by the gain.

        Raises CableLengthError for lengths no configuration produces (the caller keeps the old shape).
        """
        L = np.asarray(cable_mm, dtype=np.float64) + self._pre
        # The offsets make each pair disagree slightly by design, hence the looser consistency check.
        a = self.cable_fk.alpha(L, tol_mm=2.0) * (1.0 + self.err.bend_gain)
        return np.asarray(np.clip(a, -self.model.limit, self.model.limit))

    def sag(self, alpha: FloatArray) -> FloatArray:
        """Rotation (3x3) about the base from gravity acting on the backbone's centroid."""
        return self._sag(alpha, self.frames(alpha))

    def _sag(self, alpha: FloatArray, frames: list[FloatArray]) -> FloatArray:
        if self.err.sag_rad_per_m == 0.0:
            return np.eye(3)
        c, gv = self.centroid(alpha, frames), GRAVITY_BASE
        # c x gravity (mm; its direction is the droop axis), written out: np.cross costs more than the rest.
        moment = np.array([c[1] * gv[2] - c[2] * gv[1], c[2] * gv[0] - c[0] * gv[2], c[0] * gv[1] - c[1] * gv[0]])
        lever = float(np.linalg.norm(moment))
        return g.rot_axis(moment, self.err.sag_rad_per_m * lever * 1e-3)

    def centroid(self, alpha: FloatArray, frames: list[FloatArray] | None = None) -> FloatArray:
        """Mean of the backbone polyline `m.backbone(model, alpha, SAG_SAMPLES)` (base, samples, connector tops),
        summed per section in closed form: the polyline itself cost 0.3 ms per motor state in motion."""
        mdl = self.model
        a = np.asarray(alpha, dtype=np.float64)
        frames = self.frames(a) if frames is None else frames
        phi = self._t[None, :] * a[:, None]
        su = (self._tS * m.g1(phi)).sum(axis=1)  # in-plane offsets of each section's samples
        sw = (self._tS * m.g2(phi)).sum(axis=1)
        total = np.zeros(3)
        base = np.eye(4)
        for i in range(N_SECTIONS):
            ct, st = math.cos(mdl.theta[i]), math.sin(mdl.theta[i])
            total += base[:3, :3] @ np.array([ct * su[i], st * su[i], sw[i]]) + SAG_SAMPLES * base[:3, 3]
            base = frames[i]
            total += base[:3, 3]
        return total / (1 + N_SECTIONS * (SAG_SAMPLES + 1))

    def tip(self, alpha_true: FloatArray) -> FloatArray:
        """True tip pose in the base frame for the true angles."""
        frames = self.frames(alpha_true)
        T = frames[-1]
        R = self._sag(alpha_true, frames)
        out = np.eye(4)
        out[:3, :3] = R @ T[:3, :3]
        out[:3, 3] = R @ T[:3, 3]
        return out

    def tip_from_cables(self, cable_mm: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(true alpha, true tip pose in the base frame) for measured cable lengths."""
        a = self.true_alpha(cable_mm)
        return a, self.tip(a)

    def tool_offset(self, length_mm: float) -> FloatArray:
        """Tip -> point `length_mm` beyond the cup end along the tip z axis."""
        return g.transform(np.eye(3), [0.0, 0.0, self.model.cup_mm + length_mm])
