"""Thread-safe fault bookkeeping of the tool head, turned into `ToolStatus` messages."""

from __future__ import annotations

import threading
import time

from services.interfaces.toolhead import Health as State
from services.interfaces.toolhead import ToolStatus


class Health:
    """Each loop reports its own part; a part is faulty until it reports good data again.

    Staleness is also judged here, from the time of the last good frame / reading, so a loop stuck
    inside a driver call still shows up as a fault.
    """

    def __init__(self, camera_name: str, camera_kind: str, sensor_kind: str, frame_timeout_s: float,
                 reading_timeout_s: float) -> None:
        self._lock = threading.Lock()
        self.camera_name, self.camera_kind, self.sensor_kind = camera_name, camera_kind, sensor_kind
        self.frame_timeout_s, self.reading_timeout_s = frame_timeout_s, reading_timeout_s
        self._start = time.monotonic()
        # Nothing has been seen yet: that is not yet a fault, only "not ok".
        self._camera: str | None = None
        self._sensor: str | None = None
        self._kin: str | None = None
        self._frame_at: float | None = None
        self._reading_at: float | None = None
        self._fps = 0.0
        self._estop: str | None = None
        self._client: str | None = None
        self._deadman: str | None = None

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

    def set_suction(self, estop: str | None, client: str | None, deadman: str | None) -> None:
        """The suction's safety state: the e-stop latch (a fault) and the commanding client (a report)."""
        with self._lock:
            self._estop, self._client, self._deadman = estop, client, deadman

    def status(self, stamp_ns: int, seq: int) -> ToolStatus:
        with self._lock:
            # Read under the lock: a loop that reports between a clock read outside and the lock would make
            # an age negative, which ToolStatus refuses (the tool head then exited with a codec error).
            now = time.monotonic()
            cam = self._camera or self._stale("camera: no frame", self._frame_at, self.frame_timeout_s, now)
            sen = self._sensor or self._stale("sensor: no reading", self._reading_at, self.reading_timeout_s, now)
            faults = [f for f in (cam, sen, self._kin, self._estop) if f]
            fa = None if self._frame_at is None else min(max(now - self._frame_at, 0.0), 86_400.0)
            ra = None if self._reading_at is None else min(max(now - self._reading_at, 0.0), 86_400.0)
            return ToolStatus(
                stamp_ns=stamp_ns, seq=seq, state=State.FAULT if faults else State.OK,
                fault="; ".join(faults)[:1024] if faults else None,
                camera=self.camera_kind, camera_ok=cam is None and self._frame_at is not None,
                sensor=self.sensor_kind, sensor_ok=sen is None and self._reading_at is not None,
                kinematics_ok=self._kin is None, frame_age_s=fa, reading_age_s=ra, camera_fps=min(self._fps, 10_000.0),
                estop=self._estop is not None, client=self._client,
                deadman=None if self._deadman is None else self._deadman[:1024],
            )

    def _stale(self, what: str, at: float | None, timeout_s: float, now: float) -> str | None:
        since = self._start if at is None else at
        if now - since <= timeout_s:
            return None
        return f"{what} for {now - since:.1f} s (timeout {timeout_s} s)" if at is not None else f"{what} yet"
