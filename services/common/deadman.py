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

    def __init__(self, timeout_s: float, monotonic: Callable[[], float] = time.monotonic) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"deadman timeout must be > 0 s, got {timeout_s}")
        self.timeout_s = timeout_s
        self._now = monotonic
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._beat: dict[str, float] = {}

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
        with self._lock:
            if client not in self._alive:
                return f"client {client!r}: liveliness token disappeared"
            last = self._beat.get(client)
            age = None if last is None else self._now() - last
        if age is None or age > self.timeout_s:
            shown = "ever" if age is None else f"{age:.3f} s"
            return f"client {client!r}: no heartbeat for {shown} (deadman {self.timeout_s} s)"
        return None
