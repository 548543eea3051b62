"""The base stage: a mobile platform with a lift that moves the robot between stations and along its axes."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated

import msgspec
import numpy as np
import numpy.typing as npt

from services.interfaces.platform import MAX_SEGMENTS, MIN_SEGMENT_MM
from services.station import geometry as g
from services.station.geometry import FloatArray
from services.station.station import Station

from .stage_motion import Limits, Profile, plan_goto, plan_path, plan_stop
from .stage_servo import ServoFollower

Speed = Annotated[float, msgspec.Meta(gt=0.0, le=500.0)]


class StageParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    transfer_speed_mm_s: Speed = 250.0  # between stations (the path speed cap of a goto)
    yaw_rate_deg_s: Annotated[float, msgspec.Meta(gt=0.0, le=360.0)] = 90.0
    move_speed_mm_s: Speed = 20.0  # default of a fine move
    max_move_speed_mm_s: Speed = 100.0
    # Per-axis drive limits of every motion and of the controlled stop (docs/platform.md "Motion profile").
    accel_mm_s2: Annotated[float, msgspec.Meta(ge=10.0, le=20_000.0)] = 500.0
    jerk_mm_s3: Annotated[float, msgspec.Meta(ge=100.0, le=1_000_000.0)] = 5_000.0
    yaw_accel_deg_s2: Annotated[float, msgspec.Meta(ge=1.0, le=10_000.0)] = 180.0
    yaw_jerk_deg_s3: Annotated[float, msgspec.Meta(ge=10.0, le=100_000.0)] = 1_800.0
    # Every controlled stop (stop, deadman, disable, link timeout): the drives' quick-stop deceleration.
    stop_accel_mm_s2: Annotated[float, msgspec.Meta(ge=10.0, le=50_000.0)] = 5_000.0
    stop_jerk_mm_s3: Annotated[float, msgspec.Meta(ge=100.0, le=10_000_000.0)] = 500_000.0
    stop_yaw_accel_deg_s2: Annotated[float, msgspec.Meta(ge=1.0, le=10_000.0)] = 720.0
    stop_yaw_jerk_deg_s3: Annotated[float, msgspec.Meta(ge=10.0, le=1_000_000.0)] = 72_000.0
    # The controller side of the deadman: with no request from its host (the platform service) for this
    # long while moving, the stage stops by itself and latches a `link timeout` fault.
    link_timeout_s: Annotated[float, msgspec.Meta(ge=0.02, le=10.0)] = 0.1
    # Servo mode (stage_servo.py): between two setpoints the target moves on along its velocity this long
    # (the host sends one per 20 ms cycle), then holds.
    servo_extrapolate_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.05
    # ... and each physics step plans to meet the target where it will be this much later (stage_servo.py).
    servo_lookahead_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.06

    def limits(self) -> Limits:
        return Limits(self.accel_mm_s2, self.jerk_mm_s3, math.radians(self.yaw_rate_deg_s),
                      math.radians(self.yaw_accel_deg_s2), math.radians(self.yaw_jerk_deg_s3),
                      self.stop_accel_mm_s2, self.stop_jerk_mm_s3, math.radians(self.stop_yaw_accel_deg_s2),
                      math.radians(self.stop_yaw_jerk_deg_s3))


class StageError(ValueError):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


class BaseStage:
    """Stage pose as position (world, mm) and yaw (rad), driven along time-optimal, jerk-limited profiles
    (Ruckig, stage_motion.py): goto and move rest to rest, a path through its straight-on junctions
    without stopping, a stop decelerating within the limits; `halt` (the e-stop) within one physics step.
    `servo` follows streamed setpoints (stage_servo.py) until a stop: it is `moving` all that time."""

    def __init__(self, station: Station, params: StageParams, start: str) -> None:
        self.station = station
        self.params = params
        self.lim = params.limits()
        if start not in station.stations:
            raise ValueError(f"start station {start!r} is not one of {sorted(station.stations)}")
        self.name = start
        self.pos, self.yaw = self._nominal(start)
        self._vel = np.zeros(4)  # x, y, z (world mm/s), yaw (rad/s)
        self._profile: Profile | None = None
        self._servo: ServoFollower | None = None
        self._t = 0.0
        self._stopping = False

    def _nominal(self, name: str) -> tuple[FloatArray, float]:
        T = self.station.stations[name]
        return T[:3, 3].copy(), math.atan2(T[1, 0], T[0, 0])

    @property
    def moving(self) -> bool:
        return self._profile is not None or self._servo is not None

    @property
    def servoing(self) -> bool:
        return self._servo is not None

    @property
    def stopping(self) -> bool:
        return self._stopping

    @property
    def profile(self) -> Profile | None:
        """The motion being followed (read-only: tests and benchmarks sample it)."""
        return self._profile

    @property
    def elapsed_s(self) -> float:
        """Time since the current motion (or stop) started."""
        return self._t

    def stage_pose(self) -> FloatArray:
        return g.transform(g.rot_z(self.yaw), self.pos)

    def base_pose(self) -> FloatArray:
        """World pose of the robot base."""
        return self.station.base_pose(self.stage_pose())

    def offset(self, pos: npt.ArrayLike | None = None) -> FloatArray:
        """Offset of `pos` (default: now) from the current station's nominal pose, in its base axes."""
        p = self.pos if pos is None else np.asarray(pos, dtype=np.float64)
        nominal = self.station.station_base(self.name)
        return np.asarray(nominal[:3, :3].T @ (p - nominal[:3, 3]))

    def goto(self, name: str) -> float:
        """Start a transfer to a station; returns its duration (s)."""
        if name not in self.station.stations:
            raise StageError("unknown_station", f"unknown station {name!r}; stations: {sorted(self.station.stations)}")
        self._busy()
        pos, yaw = self._nominal(name)
        # The shorter way round; the target yaw is then unwrapped to the current one.
        target = np.append(pos, self.yaw + _wrap(yaw - self.yaw))
        profile = plan_goto(self._q(), target, self.params.transfer_speed_mm_s, self.lim)
        self.name = name
        return self._start(profile)

    def move(self, delta_base_mm: npt.ArrayLike, speed_mm_s: float | None) -> float:
        """Start a relative move along the current robot base axes; returns its duration (s)."""
        return self.path([(delta_base_mm, speed_mm_s)])

    def path(self, segments: Sequence[tuple[npt.ArrayLike, float | None]]) -> float:
        """Start blended relative segments (robot base axes, each from the previous end); returns the duration."""
        self._busy()
        if not 1 <= len(segments) <= MAX_SEGMENTS:
            raise StageError("bad_request", f"a path has 1..{MAX_SEGMENTS} segments, got {len(segments)}")
        R = self.base_pose()[:3, :3]
        travel = np.asarray(self.station.cfg.stage.travel_mm)
        end = self.pos.copy()
        deltas, speeds = [], []
        for i, (delta, speed_mm_s) in enumerate(segments, 1):
            d = np.asarray(delta, dtype=np.float64)
            speed = self.params.move_speed_mm_s if speed_mm_s is None else float(speed_mm_s)
            what = "move" if len(segments) == 1 else f"segment {i}"
            if d.shape != (3,) or not np.all(np.isfinite(d)) or not math.isfinite(speed) or speed <= 0.0:
                raise StageError("bad_request", f"{what}: delta_mm must be 3 finite numbers and the speed positive")
            if speed > self.params.max_move_speed_mm_s:
                raise StageError("out_of_range", f"{what}: speed {speed} mm/s above max_move_speed_mm_s "
                                 f"{self.params.max_move_speed_mm_s}")
            if len(segments) > 1 and float(np.linalg.norm(d)) < MIN_SEGMENT_MM:
                raise StageError("bad_request", f"{what}: {d.tolist()} mm is shorter than {MIN_SEGMENT_MM} mm")
            end = end + R @ d
            off = self.offset(end)
            if np.any(np.abs(off) > travel + 1e-9):
                raise StageError(
                    "out_of_range",
                    f"{what} {d.round(3).tolist()} mm ends at offset {off.round(3).tolist()} mm from station "
                    f"{self.name!r}, beyond the travel +/-{travel.tolist()} mm",
                )
            deltas.append(R @ d)
            speeds.append(speed)
        if len(segments) == 1 and float(np.linalg.norm(deltas[0])) < MIN_SEGMENT_MM:
            return 0.0  # a zero move: done at once, as before
        try:
            profile = plan_path(self._q(), np.asarray(deltas), speeds, self.lim)
        except ValueError as exc:  # Ruckig found no profile: nothing starts
            raise StageError("out_of_range", f"no stage profile for this motion: {exc}") from None
        return self._start(profile)

    def servo(self, target_mm: npt.ArrayLike, velocity_mm_s: npt.ArrayLike, speed_mm_s: float) -> None:
        """Follow this setpoint (offset and velocity along the current station's robot base axes) from now on;
        the first one starts the servo mode (from rest), every later one replaces the target."""
        if self._servo is None:
            self._busy()
        t = np.asarray(target_mm, dtype=np.float64)
        v = np.asarray(velocity_mm_s, dtype=np.float64)
        if t.shape != (3,) or v.shape != (3,) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))
                                                      and math.isfinite(speed_mm_s)) or speed_mm_s <= 0.0:
            raise StageError("bad_request", "servo: target_mm and velocity_mm_s must be 3 finite numbers, the speed "
                             "positive")
        if speed_mm_s > self.params.max_move_speed_mm_s:
            raise StageError("out_of_range", f"servo: speed {speed_mm_s} mm/s above max_move_speed_mm_s "
                             f"{self.params.max_move_speed_mm_s}")
        travel = np.asarray(self.station.cfg.stage.travel_mm)
        if np.any(np.abs(t) > travel + 1e-9):
            raise StageError("out_of_range", f"servo target {t.round(3).tolist()} mm from station {self.name!r} is "
                             f"beyond the travel +/-{travel.tolist()} mm")
        nominal = self.station.station_base(self.name)
        R = nominal[:3, :3]
        if self._servo is None:
            self._servo = ServoFollower(self.pos, self.params.accel_mm_s2, self.params.jerk_mm_s3,
                                        self.params.servo_extrapolate_s, self.params.servo_lookahead_s)
            self._t = 0.0
        self._servo.set_target(nominal[:3, 3] + R @ t, R @ v, speed_mm_s)

    def velocity(self) -> FloatArray:
        """Velocity (mm/s) along the current station's robot base axes; zero at rest."""
        nominal = self.station.station_base(self.name)
        return np.asarray(nominal[:3, :3].T @ self._vel[:3])

    def velocity_world(self) -> FloatArray:
        """Velocity (mm/s) along the world axes (the stage's drive axes): what its limits apply to."""
        return self._vel[:3].copy()

    def speed(self) -> float:
        return float(np.linalg.norm(self._vel[:3]))

    def stop(self) -> float:
        """Controlled stop (category 2): decelerate within the limits, then hold; returns its duration (s)."""
        if self._servo is not None:
            v, a = np.append(self._servo.vel, 0.0), np.append(self._servo.acc, 0.0)
            self._servo = None
        elif self._profile is None or self._stopping:
            return 0.0 if self._profile is None else self._profile.duration - self._t
        else:
            _, v, a = self._profile.at(self._t)
        try:
            profile = plan_stop(self._q(), v, a, self.lim)
        except ValueError:  # no stop profile (not expected): a stop must never fail, so stop at once
            self.halt()
            return 0.0
        self._stopping = True
        return self._start(profile)

    def halt(self) -> None:
        """Stop at once and hold (the e-stop: the drive's maximum deceleration, within one physics step)."""
        self._profile = None
        self._servo = None
        self._stopping = False
        self._vel = np.zeros(4)

    def _q(self) -> FloatArray:
        return np.append(self.pos, self.yaw)

    def _busy(self) -> None:
        if self._servo is not None:
            raise StageError("busy", f"the stage is servoing (station {self.name!r}); send stop first")
        if self._profile is not None:
            what = "stopping" if self._stopping else "moving"
            raise StageError("busy", f"the stage is {what} (station {self.name!r}); send stop first")

    def _start(self, profile: Profile) -> float:
        self._profile, self._t = profile, 0.0
        if profile.duration <= 0.0:
            self.halt()
        return profile.duration

    def step(self, dt: float) -> bool:
        """Advance by dt seconds; True on the step the stage arrives (the end of a motion, not of a stop)."""
        if self._servo is not None:
            self._servo.step(dt)
            self.pos, self._vel = self._servo.pos.copy(), np.append(self._servo.vel, 0.0)
            return False
        prof = self._profile
        if prof is None:
            return False
        self._t = min(self._t + dt, prof.duration)
        p, v, _ = prof.at(self._t)
        self.pos, self.yaw = p[:3].copy(), float(p[3])
        if self._t < prof.duration:
            self._vel = v
            return False
        arrived = not self._stopping
        self.halt()
        return arrived


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
