"""The compliant pharyngeal wall: a spring-damper along its normal and Coulomb friction on the tangential slip."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np

from services.station.geometry import FloatArray


class WallParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[sim.patient.wall]`. Off: the station's linear spring on the normal, no damping, no friction."""

    enabled: bool = False
    # None: the station's [patient] stiffness_n_per_mm. Soft tissue over the cervical spine: 0.3-3 N/mm.
    stiffness_n_per_mm: Annotated[float, msgspec.Meta(gt=0.0, le=20.0)] | None = None
    damping_n_s_per_mm: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.02
    friction: Annotated[float, msgspec.Meta(ge=0.0, le=2.0)] = 0.3  # Coulomb coefficient, wet mucosa
    # Below this slip speed the friction is viscous (force proportional to the slip): the regularised Coulomb
    # law has no discontinuity at zero slip, so a fixed step integrates it without chatter.
    stick_mm_s: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5


@dataclass(frozen=True)
class WallContact:
    penetration_mm: float  # along the inward normal (negative: clear of the wall)
    rate_mm_s: float  # d penetration / dt: the tip against the moving wall
    normal_n: float  # the wall's push along its outward normal, >= 0 (it never pulls)
    friction_n: FloatArray  # 3, on the tip, opposing the slip
    axial_n: float  # what the tool's axial load cell reads: positive when the swab is pushed back


class Wall:
    """The wall law with the little history its rates need: the tip's position relative to the wall point."""

    def __init__(self, p: WallParams, station_stiffness_n_per_mm: float) -> None:
        self.p = p
        self.k = p.stiffness_n_per_mm if p.stiffness_n_per_mm is not None else station_stiffness_n_per_mm
        self._rel: FloatArray | None = None

    def forget(self) -> None:
        """No swab tip to follow (none held, or it broke): the next contact starts without a rate."""
        self._rel = None

    def contact(self, tip: FloatArray, axis: FloatArray, point: FloatArray, normal: FloatArray,
                dt: float) -> WallContact:
        """The wall at `point` (outward unit `normal`, where the target is now) on the swab tip `tip` whose shaft
        points along unit `axis` (toward the head), after a step of dt seconds.

        Rates are finite differences of the tip relative to the wall point over the step, so the wall's own
        motion counts: a head moving onto a still swab presses as a swab pushed into a still head.
        """
        rel = tip - point
        vel = (rel - self._rel) / dt if self._rel is not None and dt > 0.0 else np.zeros(3)
        self._rel = rel
        pen = -float(rel @ normal)
        rate = -float(vel @ normal)
        if pen <= 0.0:
            return WallContact(pen, rate, 0.0, np.zeros(3), 0.0)
        fn = max(0.0, self.k * pen + self.p.damping_n_s_per_mm * rate)
        slip = vel - float(vel @ normal) * normal
        speed = float(np.linalg.norm(slip))
        friction = -self.p.friction * fn * slip / max(speed, self.p.stick_mm_s)
        axial = fn * max(0.0, -float(normal @ axis)) - float(friction @ axis)
        return WallContact(pen, rate, fn, friction, axial)
