"""The base stage: a mobile platform with a lift that moves the robot between stations and along its axes."""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np
import numpy.typing as npt

from services.station import geometry as g
from services.station.geometry import FloatArray
from services.station.station import Station

Speed = Annotated[float, msgspec.Meta(gt=0.0, le=500.0)]


class StageParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    transfer_speed_mm_s: Speed = 250.0  # between stations
    yaw_rate_deg_s: Annotated[float, msgspec.Meta(gt=0.0, le=360.0)] = 90.0
    move_speed_mm_s: Speed = 20.0  # default of a fine move
    max_move_speed_mm_s: Speed = 100.0
    # The controller side of the deadman: with no request from its host (the platform service) for this
    # long while moving, the stage stops by itself and latches a `link timeout` fault.
    link_timeout_s: Annotated[float, msgspec.Meta(ge=0.02, le=10.0)] = 0.1


class StageError(ValueError):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


class BaseStage:
    """Stage pose as position (world, mm) and yaw (rad); moves at constant speed toward a target."""

    def __init__(self, station: Station, params: StageParams, start: str) -> None:
        self.station = station
        self.params = params
        if start not in station.stations:
            raise ValueError(f"start station {start!r} is not one of {sorted(station.stations)}")
        self.name = start
        self.pos, self.yaw = self._nominal(start)
        self._target: tuple[FloatArray, float] | None = None
        self._speed = params.transfer_speed_mm_s

    def _nominal(self, name: str) -> tuple[FloatArray, float]:
        T = self.station.stations[name]
        return T[:3, 3].copy(), math.atan2(T[1, 0], T[0, 0])

    @property
    def moving(self) -> bool:
        return self._target is not None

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
        self.name = name
        pos, yaw = self._nominal(name)
        self._speed = self.params.transfer_speed_mm_s
        return self._start(pos, yaw)

    def move(self, delta_base_mm: npt.ArrayLike, speed_mm_s: float | None) -> float:
        """Start a relative move along the current robot base axes; returns its duration (s)."""
        self._busy()
        d = np.asarray(delta_base_mm, dtype=np.float64)
        speed = self.params.move_speed_mm_s if speed_mm_s is None else speed_mm_s
        if speed > self.params.max_move_speed_mm_s:
            raise StageError("out_of_range", f"speed {speed} mm/s above max_move_speed_mm_s "
                             f"{self.params.max_move_speed_mm_s}")
        target = self.pos + self.base_pose()[:3, :3] @ d
        off = self.offset(target)
        travel = np.asarray(self.station.cfg.stage.travel_mm)
        if np.any(np.abs(off) > travel + 1e-9):
            raise StageError(
                "out_of_range",
                f"move {d.round(3).tolist()} mm ends at offset {off.round(3).tolist()} mm from station "
                f"{self.name!r}, beyond the travel +/-{travel.tolist()} mm",
            )
        self._speed = speed
        return self._start(target, self.yaw)

    def velocity(self) -> FloatArray:
        """Velocity (mm/s) along the current station's robot base axes; zero at rest."""
        if self._target is None:
            return np.zeros(3)
        pos, yaw = self._target
        d = pos - self.pos
        duration = max(float(np.linalg.norm(d)) / self._speed,
                       abs(_wrap(yaw - self.yaw)) / math.radians(self.params.yaw_rate_deg_s))
        if duration <= 0.0:
            return np.zeros(3)
        nominal = self.station.station_base(self.name)
        return np.asarray(nominal[:3, :3].T @ (d / duration))

    def stop(self) -> None:
        """Stop and hold where it is (the simulated drive stops within one physics step)."""
        self._target = None

    def _busy(self) -> None:
        if self._target is not None:
            raise StageError("busy", f"the stage is moving (station {self.name!r}); send stop first")

    def _start(self, pos: FloatArray, yaw: float) -> float:
        self._target = (pos, yaw)
        dist = float(np.linalg.norm(pos - self.pos))
        turn = abs(_wrap(yaw - self.yaw))
        duration = max(dist / self._speed, turn / math.radians(self.params.yaw_rate_deg_s))
        if duration == 0.0:
            self._target = None
        return duration

    def step(self, dt: float) -> bool:
        """Advance by dt seconds; True on the step the stage arrives."""
        if self._target is None:
            return False
        pos, yaw = self._target
        d = pos - self.pos
        dist = float(np.linalg.norm(d))
        turn = _wrap(yaw - self.yaw)
        # Position and yaw finish together, so the path between stations is a straight line.
        duration = max(dist / self._speed, abs(turn) / math.radians(self.params.yaw_rate_deg_s))
        if duration <= dt:
            self.pos, self.yaw = pos.copy(), yaw
            self._target = None
            return True
        f = dt / duration
        self.pos = self.pos + f * d
        self.yaw = self.yaw + f * turn
        return False


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
