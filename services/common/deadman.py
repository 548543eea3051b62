"""The deadman every actuator runs on its commanding client: liveliness token plus heartbeat age."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class Deadman:
    """Which clients are alive (their `<prefix>/alive/<client>` token) and when each last spoke.

    A moving actuator calls `check(client)` every control cycle and stops when it returns a reason: the
    client's token went away (the Zenoh lease, about 1 s) or its heartbeat on `<prefix>/safety/heartbeat`
    is older than `timeout_s` (default 0.1 s: far faster than the lease, and independent of it, so a
    frozen or partitioned commander stops motion within one heartbeat timeout plus one cycle).

    Fed from the service's command thread (liveliness samples, heartbeats, commands) and read by the
    control thread, hence the lock. Times are local receive times on the monotonic clock, so a client
    with a skewed wall clock cannot fool it.
    """

    def __init__(self, timeout_s: float, monotonic: Callable[[], float] = time.monotonic,
                 cycle_s: float | None = None) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"deadman timeout must be > 0 s, got {timeout_s}")
        self.timeout_s = timeout_s
        self._now = monotonic
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._beat: dict[str, float] = {}
        # Silence is counted only while this listener runs. `check()` is called once per control cycle;
        # a gap between two checks longer than two cycles means this process was not running (the whole
        # machine stalled: measured 0.1-0.22 s on the test VM, above any real-time priority), and then
        # it could not have heard a heartbeat either. Such a gap counts as two cycles, not its length, so
        # a stall of the listener alone never reads as a silent commander, while a listener that is merely
        # slow still trips (each slow cycle counts two cycles of silence). None: wall time, no correction.
        self.cap_s = None if cycle_s is None else 2.0 * cycle_s
        self._last_check: float | None = None
        self._silent: dict[str, float] = {}  # client -> silence counted while listening
        self.stalls = 0  # checks that found this listener had stalled

    def token(self, client: str, present: bool) -> None:
        with self._lock:
            if present:
                self._alive.add(client)
            else:
                self._alive.discard(client)

    def beat(self, client: str) -> None:
        with self._lock:
            self._beat[client] = self._now()

    def is_alive(self, client: str) -> bool:
        with self._lock:
            return client in self._alive

    def age_s(self, client: str) -> float | None:
        """Seconds since `client` last spoke (None: never)."""
        with self._lock:
            last = self._beat.get(client)
            return None if last is None else self._now() - last

    def check(self, client: str) -> str | None:
        """None while `client` may keep commanding; otherwise why motion must stop."""
        now = self._now()
        with self._lock:
            if client not in self._alive:
                return f"client {client!r}: liveliness token disappeared"
            last = self._beat.get(client)
            age = None if last is None else now - last
            prev, self._last_check = self._last_check, now
            if age is not None and self.cap_s is not None:
                age = self._listening_silence(client, age, now, prev)
        if age is None or age > self.timeout_s:
            shown = "ever" if age is None else f"{age:.3f} s"
            return f"client {client!r}: no heartbeat for {shown} (deadman {self.timeout_s} s)"
        return None

    def _listening_silence(self, client: str, age: float, now: float, prev: float | None) -> float:
        assert self.cap_s is not None
        gap = self.cap_s if prev is None else now - prev
        if gap > self.cap_s:
            self.stalls += 1
        silent = self._silent.get(client, 0.0)
        # Silence restarts at the last heartbeat if it came since the previous check.
        silent = age if prev is None or age < gap else silent + min(gap, self.cap_s)
        self._silent[client] = silent = min(silent, age)
        return silent
