"""The region-of-interest tracker finds what a full-frame search finds, with the same corners and poses."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from services.station import geometry as g
from services.vision.config import DetectorConfig, Intrinsics, MarkerConfig, RenderParams
from services.vision.detector import FiducialDetector
from services.vision.render import MarkerRenderer, MarkerView
from services.vision.tracker import Tracker

INTR = Intrinsics()
MARKERS = {i: MarkerConfig(i, f"obj{i}", 24.0) for i in range(3)}
FACING = np.diag([1.0, -1.0, -1.0])


def _pose(k: int, phase: float, range_mm: float) -> np.ndarray:
    """A marker sweeping across the view and turning, as the tip camera sees it while the arm moves."""
    t = 0.05 * k + phase
    R = g.rot_axis([math.sin(t), math.cos(t), 0.3], math.radians(25.0 * math.sin(1.3 * t))) @ FACING
    return g.transform(R, [60.0 * math.sin(t), 40.0 * math.cos(0.7 * t), range_mm + 30.0 * math.sin(0.5 * t)])


@pytest.fixture(autouse=True)
def _one_opencv_thread():
    """As the tool head runs it (services/vision/service.py): ArUco's parallel candidate search with several
    threads can keep a different one of two near candidates on a busy machine (seen under the CPU hog: one
    corner 0.023 px off), which is not the windowed search's doing."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    yield
    cv2.setNumThreads(before)


def test_tracked_frames_match_full_frame_search_and_new_markers_are_found_within_full_every():
    renderer = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(seed=11))
    full, det = FiducialDetector(INTR, DetectorConfig(), MARKERS), FiducialDetector(INTR, DetectorConfig(), MARKERS)
    tracker = Tracker(det, full_every=6)
    late = 0
    appeared: dict[int, int] = {}  # marker id -> the frame it came into view (found by a full search)
    for k in range(120):
        views = [MarkerView(0, 24.0, _pose(k, 0.0, 140.0))]
        if k >= 40:  # a second marker comes into view mid-sequence, a third leaves it
            views.append(MarkerView(1, 24.0, _pose(k, 2.0, 200.0)))
        if k < 80:
            views.append(MarkerView(2, 24.0, _pose(k, 4.0, 260.0)))
        img = renderer.render_gray(views, 0.033 * k)
        want = {o.marker_id: o for o in full.detect(img)}
        got, searched_full = tracker.detect(img)
        by_id = {o.marker_id: o for o in got}
        assert len(by_id) == len(got)
        for mid in want:
            appeared.setdefault(mid, k)
        for mid in set(want) - set(by_id):
            # Only a marker new in the view may be missed, and only until the next full search.
            late += 1
            assert not searched_full and k - appeared[mid] < 6, (k, mid, appeared)
        for mid in set(appeared) - set(want):
            del appeared[mid]
        for mid, o in by_id.items():
            # Same corners to 1e-3 px and the same pose to 1e-3 mm as the whole frame's search.
            assert np.abs(o.corners_px - want[mid].corners_px).max() < 1e-3, (k, mid)
            assert np.abs(o.T_cam_marker[:3, 3] - want[mid].T_cam_marker[:3, 3]).max() < 1e-3, (k, mid)
    assert tracker.windowed > 80 and late <= 15, (tracker.full, tracker.windowed, late)


def test_full_every_one_searches_every_frame_in_full_and_a_lost_marker_is_searched_again_at_once():
    renderer = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(seed=12))
    det = FiducialDetector(INTR, DetectorConfig(), MARKERS)
    every = Tracker(det, full_every=1)
    img = renderer.render_gray([MarkerView(0, 24.0, _pose(0, 0.0, 150.0))], 0.0)
    assert all(every.detect(img)[1] for _ in range(3)) and every.windowed == 0
    tracker = Tracker(det, full_every=100)
    assert tracker.detect(img)[1]
    # The marker jumps far outside its window between two frames: found anyway, by a full search.
    jumped = renderer.render_gray([MarkerView(0, 24.0, g.transform(FACING, [-45.0, -30.0, 150.0]))], 0.1)
    obs, searched_full = tracker.detect(jumped)
    assert searched_full and [o.marker_id for o in obs] == [0] and tracker.windowed == 1
    obs, searched_full = tracker.detect(jumped)
    assert not searched_full and [o.marker_id for o in obs] == [0]
