"""The physics loop's pacing: every step on a fixed grid while anything can change, asleep through a still world."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

# A rest is slept in naps of at most this long, so a stop is noticed within it (a wake ends a nap at once).
NAP_S = 0.1


class PhysicsPacer:
    """RateTimer's drift-free grid (deadline j at start + j / hz, missed deadlines skipped and counted in
    `overruns`), plus `rest`: pass over steps that would change and send nothing without waking for each.

    A step passed over is one the loop counts as done: the world was at a fixed point of its physics (such a
    step changes nothing, whatever its dt) and the step sends nothing. `wake` (set on any thread when an input
    arrives) ends a nap at once; `still()` then says whether the rest goes on (an input that changes nothing,
    e.g. a motor state repeating its lengths) or ends, and the next step runs at the next grid deadline: an
    input waits no longer for its step than with every step run.
    """

    def __init__(self, hz: float, stop: threading.Event, wake: threading.Event,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if not (0.0 < hz < 100_000):
            raise ValueError(f"rate must be in (0, 100000) Hz, got {hz}")
        self.period_s = 1.0 / hz
        self._stop = stop
        self.wake = wake
        self._now = monotonic
        self._start = monotonic()
        self._j = 0  # grid index of the last deadline waited for (or passed over)
        self.overruns = 0
        self.rested = 0  # steps passed over at rest

    def deadline(self) -> float:
        """The last deadline waited for or passed over: when the latest step (done or passed over) was due."""
        return self._start + self._j * self.period_s

    def wait(self) -> bool:
        """Sleep until the next deadline (RateTimer.wait); False once `stop` is set."""
        self._j += 1
        deadline = self._start + self._j * self.period_s
        now = self._now()
        if now > deadline:
            missed = int((now - deadline) / self.period_s)
            if missed:
                self.overruns += missed
                self._j += missed
                deadline = self._start + self._j * self.period_s
        return not self._stop.wait(max(0.0, deadline - self._now()))

    def rest(self, steps: int, still: Callable[[], bool]) -> int:
        """Pass over up to `steps` steps: sleep until the deadline of the step after them (the next `wait`
        then returns at once), while `still()` holds; it is asked first and after every wake (`wake` is
        cleared before each ask, so an input arriving after it ends the next nap). Returns how many steps
        were passed over: those whose deadlines are behind when the rest ends."""
        if steps <= 0:
            return 0
        last = self._j + steps  # the last step passed over; the one after it ends the rest
        end = self._start + (last + 1) * self.period_s
        while not self._stop.is_set():
            self.wake.clear()
            if not still():
                break
            left = end - self._now()
            if left <= 0.0:
                break
            self.wake.wait(min(left, NAP_S))
        behind = int((self._now() - self._start) / self.period_s)  # the latest deadline not in the future
        passed = min(max(behind - self._j, 0), steps)
        self._j += passed
        self.rested += passed
        return passed
