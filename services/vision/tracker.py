"""Marker tracking: search only around the markers of the last frame, the whole frame every N frames."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .detector import FiducialDetector, Observation, gray_of
from .render import Rect, merged, pad

# Search window around a marker's predicted corners: its quiet zone (a sixth of a 4x4 marker's side) and
# the corner refinement's and thresholds' neighbourhoods (<= 23 px), with room for a faster move than the last.
MARGIN_PX = 24
MARGIN_OF_SIDE = 0.25


class Tracker:
    """The standard region-of-interest tracker in front of a FiducialDetector.

    A frame is searched in full when `full_every` frames have passed since the last full search, when
    nothing is tracked, or when a tracked marker is not found again in its window (searched again in
    full at once, on the same frame): a marker that is seen is never dropped for being outside a window,
    and a marker entering the view is found within `full_every` frames.
    """

    def __init__(self, detector: FiducialDetector, full_every: int) -> None:
        self.detector = detector
        self.full_every = full_every
        self._last: list[Observation] = []
        self._motion: dict[int, npt.NDArray[np.float64]] = {}  # marker id -> corner shift of the last frame
        self._since_full = 0
        self.full = self.windowed = 0  # searches of each kind, for the log

    def detect(self, image: npt.NDArray[np.uint8], full: bool = False) -> tuple[list[Observation], bool]:
        """The markers in a frame (BGR or grey), and whether the whole frame was searched."""
        gray = gray_of(image)
        h, w = gray.shape
        obs: list[Observation] | None = None
        if not full and self._last and self._since_full + 1 < self.full_every:
            obs = self.detector.detect_in(gray, self.windows(w, h))
            self.windowed += 1
            if sorted(o.marker_id for o in obs) != sorted(o.marker_id for o in self._last):
                obs = None  # one was lost (or doubled): the whole frame decides
        if obs is None:
            obs = self.detector.detect_in(gray, [(0, 0, w, h)])
            self.full += 1
            self._since_full = 0
            full = True
        else:
            self._since_full += 1
        self._track(obs)
        return obs, full

    def windows(self, w: int, h: int) -> list[Rect]:
        """Where the tracked markers are expected: last corners plus their last shift, with a margin."""
        rects: list[Rect] = []
        for o in self._last:
            c = o.corners_px + self._motion.get(o.marker_id, 0.0)
            side = float(np.max(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
            shift = float(np.max(np.abs(self._motion.get(o.marker_id, np.zeros(2)))))
            m = int(MARGIN_PX + MARGIN_OF_SIDE * side + shift)
            lo, hi = np.floor(c.min(axis=0)).astype(int), np.ceil(c.max(axis=0)).astype(int) + 1
            rects.append(pad((int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])), m, w, h))
        return merged(rects)

    def _track(self, obs: list[Observation]) -> None:
        ids = [o.marker_id for o in obs]
        before = {o.marker_id: o for o in self._last}
        self._motion = {}
        for o in obs:
            prev = before.get(o.marker_id)
            if prev is not None and ids.count(o.marker_id) == 1:
                self._motion[o.marker_id] = np.mean(o.corners_px - prev.corners_px, axis=0)
        self._last = obs
