"""The tip-pose buffer: raw states kept by the Zenoh callback, decoded and checked only when a frame asks."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from services.common.clock import WallClock
from services.vision.tips import TipBuffer

from .test_vision_opencv import tip_state

S = 1_000_000_000


class FixedClock(WallClock):
    def __init__(self, now_ns: int) -> None:
        self.t = now_ns

    def now_ns(self) -> int:
        return self.t


def _sample(data: bytes) -> Any:
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))


def test_nearest_pose_by_stamp_in_any_arrival_order_and_only_within_the_skew():
    clock = FixedClock(100 * S)
    tips = TipBuffer(clock, window_ns=S, stamp_window_s=1.0, n=8)
    for k in (3, 1, 2, 5, 4):  # out of order: the buffer keeps them sorted by stamp
        tips.on_sample(_sample(tip_state(k, 100 * S + k * 10_000_000, np.eye(4) * k)))
    assert tips._stamps == []  # nothing decoded until a frame asks
    stamp, tip = tips.nearest(100 * S + 21_000_000, max_skew_ns=5_000_000)  # type: ignore[misc]
    assert stamp == 100 * S + 20_000_000 and tip[0, 0] == 2
    assert tips.nearest(100 * S + 80_000_000, max_skew_ns=5_000_000) is None  # 30 ms from the newest
    assert tips.latest_stamp() == 100 * S + 50_000_000
    for k in range(6, 20):  # bounded: the oldest go
        tips.on_sample(_sample(tip_state(k, 100 * S + k * 10_000_000, np.eye(4))))
    assert tips.latest_stamp() == 100 * S + 190_000_000 and len(tips._stamps) == 8


def test_states_outside_the_window_at_arrival_and_garbage_are_never_kept():
    clock = FixedClock(100 * S)
    tips = TipBuffer(clock, window_ns=S, stamp_window_s=1.0)
    tips.on_sample(_sample(tip_state(1, 98 * S, np.eye(4))))  # 2 s before the clock when it arrived
    tips.on_sample(_sample(b"{not a state"))
    clock.t = 98 * S  # judged at arrival, not when the camera thread decodes it
    assert tips.latest_stamp() is None and tips.nearest(98 * S, S) is None
    tips.on_sample(_sample(tip_state(2, 98 * S, np.eye(4))))
    assert tips.latest_stamp() == 98 * S
