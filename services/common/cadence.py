"""State rates at rest: every state while something happens, a keepalive at rest; a loop that wakes at once."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class StateCadence:
    """Which of a control loop's states to publish (issue 14: a robot at rest costs little).

    `due(active, key)` once per cycle: True while the device is `active` (moving, homing, stopping, a
    command or clear applied, an event emitted) or its `key` (everything in the state but stamp, seq and
    counters) differs from the last cycle's, and for `tail_s` after the last such cycle, so the first
    at-rest state goes out at once and every state stamped after an event of that last cycle follows at
    the full rate too (a consumer waiting for "the first state after the mark" never waits a keepalive
    period). At rest: one state per `1 / idle_hz`, within half a control cycle (`cycle_s`) of it.
    """

    def __init__(self, idle_hz: float, cycle_s: float, tail_s: float,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if not (idle_hz > 0.0 and cycle_s > 0.0 and tail_s >= 0.0):
            raise ValueError(f"bad cadence: idle {idle_hz} Hz, cycle {cycle_s} s, tail {tail_s} s")
        self.period_s = 1.0 / idle_hz
        self.slack_s = 0.5 * cycle_s  # a keepalive due within half a cycle goes now, not a cycle late
        self.tail_s = tail_s
        self._now = monotonic
        self._key: object = object()  # differs from any first key: the first state is always published
        self._busy_until = float("-inf")
        self._last_pub = float("-inf")
        self.skipped = 0  # states not published (at rest)

    @property
    def resting(self) -> bool:
        """Nothing happened for `tail_s`: the loop may slow down (the platform's idle cycle)."""
        return self._now() >= self._busy_until

    def due(self, active: bool, key: object) -> bool:
        now = self._now()
        if key != self._key:
            self._key = key
            active = True
        if active:
            self._busy_until = now + self.tail_s
        if active or now < self._busy_until or now - self._last_pub >= self.period_s - self.slack_s:
            self._last_pub = now
            return True
        self.skipped += 1
        return False


class WakingTimer:
    """Paces a loop at `hz` while active and at `idle_hz` at rest; at rest `wake` (set by a command, a clear or
    an e-stop on any thread) starts the next cycle at once, yet never sooner than one active period after
    the last cycle began: an input waits at most one active period, as with a plain RateTimer at `hz`.

    Active cycles keep RateTimer's drift-free grid (anchored where the loop became active) and count
    skipped deadlines in `overruns`. `wait` returns False once `stop` is set; at rest a stop is noticed
    within one idle period at most (a wake ends the wait sooner).
    """

    def __init__(self, hz: float, idle_hz: float, stop: threading.Event, wake: threading.Event,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        if not (0.0 < idle_hz <= hz < 100_000):
            raise ValueError(f"rates must satisfy 0 < idle {idle_hz} <= {hz} Hz < 100000")
        self.period_s = 1.0 / hz
        self.idle_period_s = 1.0 / idle_hz
        self._stop = stop
        self.wake = wake
        self._now = monotonic
        self._anchor = self._last = monotonic()
        self._k = 0
        self.overruns = 0
        self.woken = 0  # idle waits ended by `wake`

    def wait(self, idle: bool) -> bool:
        if self._stop.is_set():
            return False
        if idle:
            now = self._now()
            woke = self.wake.wait(max(0.0, self._last + self.idle_period_s - now))
            if woke:
                self.woken += 1
                early = self._last + self.period_s
                if self._stop.wait(max(0.0, early - self._now())):
                    return False
            self._anchor, self._k = self._now(), 0
        else:
            self._k += 1
            deadline = self._anchor + self._k * self.period_s
            now = self._now()
            if now > deadline:
                missed = int((now - deadline) / self.period_s)
                if missed:
                    self.overruns += missed
                    self._k += missed
                    deadline = self._anchor + self._k * self.period_s
            if self._stop.wait(max(0.0, deadline - self._now())):
                return False
        # Cleared before the cycle: whatever sets it from here on is handled by this cycle or wakes the next.
        self.wake.clear()
        self._last = self._now()
        return not self._stop.is_set()
