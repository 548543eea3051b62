"""The commanding client's heartbeat, from its own thread, only while the runner's dispatcher turns.

Every actuator's deadman stops motion when the heartbeat of its commanding client is older than its
`deadman_s`. A heartbeat from a thread that beats regardless would keep a frozen runner (a step stuck in a
loop, a blocked call) looking alive, so this one beats only while the dispatcher has completed an iteration
within `stall_s`: a frozen runner falls silent to every deadman.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec

from services.common.keys import Keys
from services.common.rate import RateTimer
from services.interfaces.safety import Heartbeat

log = logging.getLogger(__name__)

CLIENT = "task"


def raw_publish(node: Any) -> Callable[[str, Heartbeat], None]:
    """`node.publish` for heartbeats, without its outgoing round-trip check (a decode of every message sent,
    50 times a second here): a heartbeat is valid by construction (this host's time.time_ns(), a sequence
    count, a constant client name), so it is encoded and put on the node's publisher as it is. A node
    without raw publishing (in-process tests) keeps its own publish."""
    put = getattr(node, "publish_raw", None)
    if put is None:
        return node.publish
    enc = msgspec.json.Encoder()

    def publish(key: str, msg: Heartbeat) -> None:
        put(key, enc.encode(msg))
    return publish


class Liveness:
    """The dispatcher calls `turn()` once per iteration; `age_s()` is how long ago it last did."""

    def __init__(self, monotonic: Callable[[], float] = time.monotonic) -> None:
        self._now = monotonic
        self._last = monotonic()

    def turn(self) -> None:
        self._last = self._now()

    def age_s(self) -> float:
        return self._now() - self._last


class HeartbeatThread:
    def __init__(self, keys: Keys, publish: Callable[[str, Heartbeat], None], seq: Callable[[str], int],
                 liveness: Liveness, period_s: float, stall_s: float) -> None:
        self.keys, self._publish, self._seq = keys, publish, seq
        self.liveness, self.period_s, self.stall_s = liveness, period_s, stall_s
        self.stop = threading.Event()
        self.beats = 0
        self.silent = False
        self.ticked = threading.Condition()  # notified after every period, beat or not (tests wait on it)
        self._thread: threading.Thread | None = None
        self._key = keys.safety_heartbeat

    def beat_once(self) -> bool:
        """One period: beat if the dispatcher turned recently. Returns whether it beat."""
        if self.liveness.age_s() > self.stall_s:
            if not self.silent:
                log.error("dispatcher stalled for %.2f s: heartbeat withheld, the actuators' deadman stops them",
                          self.liveness.age_s())
                self.silent = True
            return False
        if self.silent:
            log.warning("dispatcher turning again: heartbeat resumed")
            self.silent = False
        k = self._key
        self._publish(k, Heartbeat(stamp_ns=time.time_ns(), seq=self._seq(k), client=CLIENT))
        self.beats += 1
        return True

    def _run(self) -> None:
        timer = RateTimer(1.0 / self.period_s, self.stop)
        while timer.wait():
            try:
                self.beat_once()
            except Exception as exc:  # a closed session at shutdown: stop beating, never crash
                log.debug("heartbeat failed: %s", exc)
            with self.ticked:
                self.ticked.notify_all()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="task-heartbeat", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
