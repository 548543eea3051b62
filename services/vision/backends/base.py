"""The hardware seams of the tool head: an abstract camera and an abstract suction/force sensor board."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import zenoh

from services.common.clock import Clock
from services.common.keys import Keys
from services.interfaces.toolhead import SuctionCmd


class CameraError(RuntimeError):
    """The camera cannot deliver frames (not opened, unplugged, end of file, wrong size)."""


class SensorError(RuntimeError):
    """The sensor board does not answer, answers garbage, or refuses a command."""


@dataclass(frozen=True)
class Frame:
    image: npt.NDArray[np.uint8]  # BGR, height x width x 3, or grey, height x width
    stamp_ns: int  # when the image was taken
    seq: int  # the camera's frame counter


@dataclass(frozen=True)
class ToolReading:
    pressure_kpa: float  # gauge
    force_n: float  # along the tool axis, compression positive
    pump_on: bool
    vent_open: bool
    stamp_ns: int  # when it was measured


@dataclass(frozen=True)
class Applied:
    """A valve command as the device confirmed it, with its newest measurement (None: none yet)."""

    pump_on: bool
    vent_open: bool
    reading: ToolReading | None


@dataclass(frozen=True)
class BackendContext:
    """What a backend may use: simulated ones talk to the simulator over the session; real ones ignore it."""

    session: zenoh.Session
    keys: Keys
    clock: Clock


class Camera(ABC):
    @abstractmethod
    def connect(self) -> None:
        """Open the device; raises CameraError naming it."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the device; safe to call twice."""

    @abstractmethod
    def read(self) -> Frame | None:
        """The next frame, or None when none is ready yet (not an error); raises CameraError."""

    def keep_alive(self) -> bool:
        """Take the device's next frame without producing an image, while nobody wants images; raises CameraError.

        True when one arrived (the camera is alive), False when none is ready yet. The default reads and
        drops the frame, so a real camera's buffer never fills with stale frames; the simulated camera
        skips the rendering.
        """
        return self.read() is not None


class ToolSensor(ABC):
    @abstractmethod
    def connect(self) -> None:
        """Open the board; raises SensorError naming it."""

    @abstractmethod
    def disconnect(self) -> None:
        """Close the board; safe to call twice."""

    @abstractmethod
    def read(self) -> ToolReading | None:
        """A new reading, or None when there is nothing newer than the last one; raises SensorError."""

    @abstractmethod
    def send(self, cmd: SuctionCmd) -> Applied:
        """Set pump and vent for `cmd` (on, vent or off); raises SensorError.

        Returns the device's state after applying it: the valves as the device confirms them and its
        newest pressure and force reading.
        """


VALVES = {SuctionCmd.ON: (True, False), SuctionCmd.VENT: (False, True), SuctionCmd.OFF: (False, False)}


def valves(cmd: SuctionCmd) -> tuple[bool, bool]:
    """(pump_on, vent_open) for a valve command (on, vent, off); nothing else ever reaches a device."""
    if cmd not in VALVES:
        raise ValueError(f"{cmd} is not a valve command")
    return VALVES[cmd]
