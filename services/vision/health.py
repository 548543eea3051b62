"""Thread-safe fault bookkeeping of the tool head, turned into `ToolStatus` messages."""

from __future__ import annotations

import threading
import time

from .messages import Health as State
from .messages import ToolStatus


class Health:
    """Each loop reports its own part; a part is faulty until it reports good data again."""

    def __init__(self, camera_name: str, camera_kind: str, sensor_kind: str) -> None:
        self._lock = threading.Lock()
        self.camera_name, self.camera_kind, self.sensor_kind = camera_name, camera_kind, sensor_kind
        # Nothing has been seen yet: that is not yet a fault, only "not ok".
        self._camera: str | None = None
        self._sensor: str | None = None
        self._kin: str | None = None
        self._frame_at: float | None = None
        self._reading_at: float | None = None
        self._fps = 0.0

    def set_camera(self, fault: str | None) -> None:
        with self._lock:
            self._camera = fault

    def camera_ok(self, fps: float) -> None:
        with self._lock:
            self._camera, self._frame_at, self._fps = None, time.monotonic(), fps

    def set_sensor(self, fault: str | None) -> None:
        with self._lock:
            self._sensor = fault

    def sensor_ok(self) -> None:
        with self._lock:
            self._sensor, self._reading_at = None, time.monotonic()

    def sensor_fault(self) -> str | None:
        with self._lock:
            return self._sensor

    def set_kinematics(self, fault: str | None) -> None:
        with self._lock:
            self._kin = fault

    def status(self, stamp_ns: int, seq: int) -> ToolStatus:
        now = time.monotonic()
        with self._lock:
            faults = [f for f in (self._camera, self._sensor, self._kin) if f]
            fa = None if self._frame_at is None else min(now - self._frame_at, 86_400.0)
            ra = None if self._reading_at is None else min(now - self._reading_at, 86_400.0)
            return ToolStatus(
                stamp_ns=stamp_ns, seq=seq, state=State.FAULT if faults else State.OK,
                fault="; ".join(faults)[:1024] if faults else None,
                camera=self.camera_kind, camera_ok=self._camera is None and self._frame_at is not None,
                sensor=self.sensor_kind, sensor_ok=self._sensor is None and self._reading_at is not None,
                kinematics_ok=self._kin is None, frame_age_s=fa, reading_age_s=ra, camera_fps=min(self._fps, 10_000.0),
            )
