"""The moving patient: seeded head motion of the patient frame (bite block, mouth, throat target), a pure function
of (seed, t), and the frame with what rides on it at a given time."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Annotated

import msgspec
import numpy as np

from services.station.geometry import FloatArray
from services.station.station import MarkerTruth, Station

from .wall import WallParams

Amp = Annotated[float, msgspec.Meta(ge=0.0, le=5.0)]  # mm: the issue's +-5 mm head motion per axis
Freq = Annotated[float, msgspec.Meta(ge=0.1, le=0.5)]  # Hz: breathing, swallowing, a restless head
TWO_PI = 2.0 * math.pi
# The drift is two slow sines of incommensurate periods (T and T * golden ratio): it wanders without repeating
# for a long time, and it is bounded by drift_mm (0.6 + 0.4).
GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0
DRIFT_WEIGHTS = (0.6, 0.4)


class MotionParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[sim.patient.motion]`: the head's motion, translations of the patient frame along the world axes."""

    enabled: bool = False
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**31)] = 0
    amplitude_mm: Annotated[list[Amp], msgspec.Meta(min_length=3, max_length=3)] = \
        msgspec.field(default_factory=lambda: [3.0, 3.0, 3.0])
    # Each axis's frequency is drawn from the seed, uniform in [lo, hi] (lo = hi: that frequency exactly).
    frequency_hz: Annotated[list[Freq], msgspec.Meta(min_length=2, max_length=2)] = \
        msgspec.field(default_factory=lambda: [0.1, 0.5])
    drift_mm: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.5  # bound per axis
    drift_period_s: Annotated[float, msgspec.Meta(ge=10.0, le=3600.0)] = 120.0
    # Jerks: a smooth (minimum-jerk) move of jerk_mm * U(0.5, 1) in a random direction over jerk_rise_s, held
    # for jerk_hold_s, back over jerk_return_s; at most one at a time, jerks_per_min on average.
    jerk_mm: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 3.0
    jerks_per_min: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 1.0
    jerk_rise_s: Annotated[float, msgspec.Meta(ge=0.05, le=2.0)] = 0.25
    jerk_hold_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.5
    jerk_return_s: Annotated[float, msgspec.Meta(ge=0.1, le=20.0)] = 1.5

    def __post_init__(self) -> None:
        lo, hi = self.frequency_hz
        if lo > hi:
            raise ValueError(f"frequency_hz [{lo}, {hi}]: the low end must not exceed the high end")
        if self.jerks_per_min / 60.0 * self.jerk_slot_s() > 1.0:
            raise ValueError(f"jerks_per_min {self.jerks_per_min}: more than one jerk per "
                             f"{self.jerk_slot_s():.2f} s slot (twice a jerk's duration)")

    def jerk_s(self) -> float:
        return self.jerk_rise_s + self.jerk_hold_s + self.jerk_return_s

    def jerk_slot_s(self) -> float:
        """Time is cut into slots of twice a jerk's duration; each holds at most one jerk, wholly inside it."""
        return 2.0 * self.jerk_s()


class PatientParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[sim.patient]`: the head's motion and the pharyngeal wall."""

    motion: MotionParams = msgspec.field(default_factory=MotionParams)
    wall: WallParams = msgspec.field(default_factory=WallParams)


def _step(u: float) -> tuple[float, float]:
    """Minimum-jerk step 0 -> 1 on u in [0, 1] and its derivative (zero velocity and acceleration at both ends)."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u)), 30.0 * u * u * (1.0 - u) ** 2


@dataclass(frozen=True)
class Jerk:
    start_s: float
    displacement_mm: FloatArray  # 3, world axes


class PatientMotion:
    """The patient frame's offset from its nominal pose (world axes, mm) and its velocity at time t (s): a pure
    function of (params, t), the same floats for the same arguments in any order of calls (replays)."""

    def __init__(self, p: MotionParams) -> None:
        self.p = p
        rng = np.random.default_rng([p.seed, 0])
        lo, hi = p.frequency_hz
        self.amp = np.asarray(p.amplitude_mm, dtype=np.float64)
        self.omega = TWO_PI * rng.uniform(lo, hi, 3)
        self.phase = rng.uniform(0.0, TWO_PI, 3)
        self.drift_omega = np.array([TWO_PI / p.drift_period_s, TWO_PI / (p.drift_period_s * GOLDEN)])
        self.drift_phase = rng.uniform(0.0, TWO_PI, (2, 3))
        self.slot_s = p.jerk_slot_s()
        self.p_jerk = p.jerks_per_min / 60.0 * self.slot_s
        self._slot: tuple[int, Jerk | None] | None = None

    def jerk(self, k: int) -> Jerk | None:
        """Slot k's jerk (or none): its own generator, seeded by (seed, 1, k), so any slot is drawn alone."""
        if self._slot is not None and self._slot[0] == k:
            return self._slot[1]
        rng = np.random.default_rng([self.p.seed, 1, k])
        u, start, mag, d = rng.uniform(), rng.uniform(), rng.uniform(0.5, 1.0), rng.standard_normal(3)
        j = None
        if u < self.p_jerk and self.p.jerk_mm > 0.0:
            d = d / max(float(np.linalg.norm(d)), 1e-12)
            j = Jerk(k * self.slot_s + start * (self.slot_s - self.p.jerk_s()), d * (mag * self.p.jerk_mm))
        self._slot = (k, j)
        return j

    def jerk_shape(self, t_s: float) -> tuple[float, float]:
        """The active jerk's fraction of its displacement at t (0..1) and that fraction's rate (1/s)."""
        j = self.jerk(math.floor(t_s / self.slot_s))
        if j is None:
            return 0.0, 0.0
        p, u = self.p, t_s - j.start_s
        if u <= 0.0 or u >= p.jerk_s():
            return 0.0, 0.0
        if u < p.jerk_rise_s:
            s, ds = _step(u / p.jerk_rise_s)
            return s, ds / p.jerk_rise_s
        u -= p.jerk_rise_s + p.jerk_hold_s
        if u <= 0.0:
            return 1.0, 0.0
        s, ds = _step(u / p.jerk_return_s)
        return 1.0 - s, -ds / p.jerk_return_s

    def parts(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(sinusoid, drift, jerk) offsets at t, mm: their sum is `offset`."""
        sine = self.amp * np.sin(self.omega * t_s + self.phase)
        w = np.asarray(DRIFT_WEIGHTS)[:, None]
        drift = self.p.drift_mm * (w * np.sin(self.drift_omega[:, None] * t_s + self.drift_phase)).sum(axis=0)
        j = self.jerk(math.floor(t_s / self.slot_s))
        frac = self.jerk_shape(t_s)[0]
        jerk = np.zeros(3) if j is None else j.displacement_mm * frac
        return sine, drift, jerk

    def offset(self, t_s: float) -> FloatArray:
        sine, drift, jerk = self.parts(t_s)
        return np.asarray(sine + drift + jerk)

    def velocity(self, t_s: float) -> FloatArray:
        """d offset / dt, mm/s (analytic)."""
        v = self.amp * self.omega * np.cos(self.omega * t_s + self.phase)
        w = np.asarray(DRIFT_WEIGHTS)[:, None]
        om = self.drift_omega[:, None]
        v = v + self.p.drift_mm * (w * om * np.cos(om * t_s + self.drift_phase)).sum(axis=0)
        j = self.jerk(math.floor(t_s / self.slot_s))
        if j is not None:
            v = v + j.displacement_mm * self.jerk_shape(t_s)[1]
        return np.asarray(v)

    def bound_mm(self) -> FloatArray:
        """The largest |offset| per axis can reach: amplitude + drift + a whole jerk."""
        return np.asarray(self.amp + self.p.drift_mm + self.p.jerk_mm)


class MovingPatient:
    """The patient frame at the world's time and what rides on it: the throat target and the bite block's marker.

    Translations only: the head's small rotations are left out (the bite block's frame keeps its orientation).
    """

    def __init__(self, station: Station, motion: PatientMotion | None) -> None:
        self.motion = motion
        self.name = station.cfg.patient.name
        self.nominal = station.patient
        self.target0, self.normal = station.target()
        self.markers0 = station.markers
        self.t_s = 0.0
        self.offset = np.zeros(3)
        self.velocity = np.zeros(3)
        self.pose = self.nominal.copy()
        self.markers: tuple[MarkerTruth, ...] = station.markers
        self.target: tuple[FloatArray, FloatArray] = (self.target0, self.normal)

    def at(self, t_s: float) -> None:
        """Move everything to time t (no motion: it stays at the nominal pose)."""
        self.t_s = t_s
        if self.motion is None:
            return
        d = self.offset = self.motion.offset(t_s)
        self.velocity = self.motion.velocity(t_s)
        self.pose = self.nominal.copy()
        self.pose[:3, 3] += d
        self.target = (self.target0 + d, self.normal)
        self.markers = tuple(_moved(mk, d) if mk.object == self.name else mk for mk in self.markers0)


def _moved(mk: MarkerTruth, d: FloatArray) -> MarkerTruth:
    pose = mk.pose.copy()
    pose[:3, 3] += d
    return replace(mk, pose=pose)
