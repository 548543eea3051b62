"""The one reconnect policy of both tool-head devices (camera, sensor board): connect, back off, detect silence."""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

RECONNECT_S = 1.0


class DeviceLink:
    """A device that may fail at any call: connected when due, retried `retry_s` after a failure.

    `poll(now, read)` is a loop's whole device handling: it connects when a retry is due, reads, turns a
    device error into a disconnect and a fault report, and reports silence (connected, but no data for
    `timeout_s`) as a fault too, so a device that stops delivering is never mistaken for a quiet one.
    Reconnecting only opens the device again: nothing is sent to it on the link's own initiative.
    """

    def __init__(self, what: str, noun: str, connect: Callable[[], None], disconnect: Callable[[], None],
                 errors: tuple[type[Exception], ...], report: Callable[[str | None], None], timeout_s: float,
                 retry_s: float = RECONNECT_S) -> None:
        self.what, self.noun = what, noun
        self._connect, self._disconnect, self._errors, self._report = connect, disconnect, errors, report
        self.timeout_s, self.retry_s = timeout_s, retry_s
        self.connected = False
        self.connects = 0  # successful connections so far (the first one included)
        self._retry_at = 0.0
        self._last_data = 0.0

    def ready(self, now: float) -> bool:
        """True when connected, connecting first if a retry is due."""
        if self.connected:
            return True
        if now < self._retry_at:
            return False
        try:
            self._connect()
        except self._errors as exc:
            self._report(f"{self.what}: {exc}")
            self._retry_at = now + self.retry_s
            return False
        self.connected, self._last_data = True, now
        self.connects += 1
        return True

    def lost(self, exc: Exception, now: float) -> None:
        """A device call failed: report it, close the device, retry later."""
        self._report(f"{self.what}: {exc}")
        self._disconnect()
        self.connected, self._retry_at = False, now + self.retry_s

    def poll(self, now: float, read: Callable[[], T | None]) -> T | None:
        """The device's next item, or None (not connected, nothing new yet, or it just failed)."""
        if not self.ready(now):
            return None
        try:
            item = read()
        except self._errors as exc:
            self.lost(exc, now)
            return None
        if item is None:
            age = now - self._last_data
            if age > self.timeout_s:
                self._report(f"{self.what}: no {self.noun} for {age:.1f} s (timeout {self.timeout_s} s)")
            return None
        self._last_data = now
        return item

    def close(self) -> None:
        self._disconnect()
        self.connected = False
