"""The input stamp window: a stamp far from the receiver's clock is rejected before it can move anything."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from services.common.runtime import ThrottledLog

log = logging.getLogger(__name__)


class StampWindow:
    """Which source stamps the runner accepts.

    `wall`: a stamp must lie in [now - past_s, now + future_s] of this host's wall clock. `sim` (a replay
    or simulated time, where stamps have nothing to do with the wall clock): the first stamp anchors the
    window, and every later one must lie within [newest - past_s, newest + future_s] of the newest accepted
    stamp. Either way one absurd stamp (2^63 - 1) cannot drag the message clock to the end of time.
    """

    def __init__(self, mode: str, past_s: float, future_s: float,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        if mode not in ("wall", "sim"):
            raise ValueError(f"unknown stamp window mode {mode!r} (expected 'wall' or 'sim')")
        self.mode = mode
        self.past_ns = int(past_s * 1e9)
        self.future_ns = int(future_s * 1e9)
        self._wall = wall_ns
        self.newest: int | None = None
        self.rejected = 0
        self._log = ThrottledLog(log, "input stamped outside the window, ignored")

    def reason(self, stamp_ns: int, reply: bool = False) -> str | None:
        """None when `stamp_ns` is acceptable, else why not (does not change the window).

        `reply`: the stamp of a reply to the runner's own query. In `sim` mode a reply can overtake the
        inputs published before it (another path through the router), so its future bound is past_s there:
        still far from the end of time, which is what the check is for.
        """
        ref = self._wall() if self.mode == "wall" else self.newest
        if ref is None:
            return None
        future = self.past_ns if reply and self.mode == "sim" else self.future_ns
        if stamp_ns > ref + future:
            return f"stamp {stamp_ns} is {(stamp_ns - ref) * 1e-9:.3f} s ahead of the {self.mode} clock " \
                   f"(limit {future * 1e-9:.3f} s)"
        if stamp_ns < ref - self.past_ns:
            return f"stamp {stamp_ns} is {(ref - stamp_ns) * 1e-9:.3f} s behind the {self.mode} clock " \
                   f"(limit {self.past_ns * 1e-9:.1f} s)"
        return None

    def accept(self, stamp_ns: int, what: str = "input") -> bool:
        """True when `stamp_ns` lies in the window (and then it counts as the newest if it is); False is
        counted and logged, throttled."""
        why = self.reason(stamp_ns)
        if why is not None:
            self.rejected += 1
            self._log(f"{what}: {why}")
            return False
        if self.newest is None or stamp_ns > self.newest:
            self.newest = stamp_ns
        return True
