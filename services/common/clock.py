"""One clock abstraction for source stamps: wall time in production, simulated time in tests and replay."""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod


class Clock(ABC):
    """Source of `stamp_ns` for every message a service publishes."""

    @abstractmethod
    def now_ns(self) -> int:
        """Current time in integer nanoseconds."""

    def now_s(self) -> float:
        return self.now_ns() * 1e-9


class WallClock(Clock):
    """Wall time (UTC epoch), so stamps from different hosts are comparable when they run NTP/PTP."""

    def now_ns(self) -> int:
        return time.time_ns()


class SimClock(Clock):
    """A clock that only moves when told to: replay and deterministic tests drive it from message stamps."""

    def __init__(self, start_ns: int = 0) -> None:
        self._ns = start_ns
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            return self._ns

    def set_ns(self, ns: int) -> None:
        with self._lock:
            # Time never runs backwards: an older stamp (a late message) leaves the clock where it is.
            if ns > self._ns:
                self._ns = ns

    def advance_ns(self, dt_ns: int) -> None:
        if dt_ns < 0:
            raise ValueError(f"SimClock cannot go backwards (advance by {dt_ns} ns)")
        with self._lock:
            self._ns += dt_ns


def make_clock(kind: str) -> Clock:
    """Build the clock named in a service config: `wall` or `sim`."""
    if kind == "wall":
        return WallClock()
    if kind == "sim":
        return SimClock()
    raise ValueError(f"unknown clock type {kind!r} (expected 'wall' or 'sim')")
