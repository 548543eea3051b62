"""The one rate timer that paces every service loop and watches the stop event."""

from __future__ import annotations

import threading
import time


class RateTimer:
    """Fixed-rate pacing on the monotonic clock, with no drift: deadlines are k/hz from the start.

    When a cycle overruns, the timer skips the missed deadlines instead of bursting to catch up, and
    counts them in `overruns` so loops can report it.
    """

    def __init__(self, hz: float, stop: threading.Event) -> None:
        if not (hz > 0 and hz < 100_000):
            raise ValueError(f"rate must be in (0, 100000) Hz, got {hz}")
        self.period_s = 1.0 / hz
        self._stop = stop
        self._start = time.monotonic()
        self._k = 0
        self.overruns = 0

    def wait(self) -> bool:
        """Sleep until the next deadline; False when the stop event is set (the loop must end)."""
        self._k += 1
        deadline = self._start + self._k * self.period_s
        now = time.monotonic()
        if now > deadline:
            missed = int((now - deadline) / self.period_s)
            if missed:
                self.overruns += missed
                self._k += missed
                deadline = self._start + self._k * self.period_s
        # Event.wait returns early when stop is set, so shutdown never waits a whole period.
        return not self._stop.wait(max(0.0, deadline - time.monotonic()))
