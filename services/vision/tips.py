"""Recent tip poses from `kinematics/state`, taken raw from Zenoh and decoded only when a frame needs one."""

from __future__ import annotations

import bisect
import collections
import logging

import numpy as np
import zenoh

from services.common.clock import Clock
from services.common.messages import CodecError, decode
from services.common.runtime import ThrottledLog
from services.interfaces.kinematics import KinematicsState

log = logging.getLogger(__name__)


class TipBuffer:
    """Recent tip poses by stamp, so each frame is paired with the tip pose of its own moment.

    The Zenoh callback only appends the raw state and its arrival time (`on_sample`); the camera thread
    decodes and checks them when a frame needs a tip pose, so nothing is decoded while nobody wants
    detections (the kinematics state comes at up to 100 Hz) and the main loop is not woken for each.
    """

    def __init__(self, clock: Clock, window_ns: int | None, stamp_window_s: float, n: int = 256) -> None:
        self.n = n
        self._raw: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=n)
        self._stamps: list[int] = []  # sorted, with the tip poses in the same order
        self._tips: list[np.ndarray] = []
        self._clock, self._window_ns, self._stamp_window_s = clock, window_ns, stamp_window_s
        self._bad = ThrottledLog(log, "kinematics state rejected")
        self._late = ThrottledLog(log, "kinematics state outside the stamp window rejected")

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: keep the bytes and when they came (the stamp window is judged at arrival)."""
        self._raw.append((self._clock.now_ns(), sample.payload.to_bytes()))

    def _take(self) -> None:
        while True:
            try:
                arrived_ns, data = self._raw.popleft()
            except IndexError:
                return
            try:
                ks = decode(data, KinematicsState)
            except CodecError as exc:
                self._bad(exc)
                continue
            if self._window_ns is not None and abs(skew := ks.stamp_ns - arrived_ns) > self._window_ns:
                self._late(f"stamp {skew * 1e-9:+.3f} s from the local clock (window +-{self._stamp_window_s} s)")
                continue
            self.add(ks.stamp_ns, np.reshape(ks.tip_pose, (4, 4)))

    def add(self, stamp_ns: int, tip: np.ndarray) -> None:
        i = bisect.bisect_right(self._stamps, stamp_ns)
        self._stamps.insert(i, stamp_ns)
        self._tips.insert(i, tip)
        if len(self._stamps) > self.n:
            del self._stamps[0], self._tips[0]

    def nearest(self, stamp_ns: int, max_skew_ns: int) -> tuple[int, np.ndarray] | None:
        self._take()
        i = bisect.bisect_left(self._stamps, stamp_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self._stamps)),
                   key=lambda j: abs(self._stamps[j] - stamp_ns), default=None)
        if best is None or abs(self._stamps[best] - stamp_ns) > max_skew_ns:
            return None
        return self._stamps[best], self._tips[best]

    def latest_stamp(self) -> int | None:
        self._take()
        return self._stamps[-1] if self._stamps else None
