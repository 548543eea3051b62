"""The viewers' copy of the detections: with only tool/detections/view subscribed the tool head takes and detects
frames at [vision] view_hz, with tool/detections subscribed at the camera rate (sim + kinematics + vision)."""

from __future__ import annotations

import itertools
import threading
import time

import msgspec
import numpy as np
import pytest
import zenoh

from services.common.messages import decode
from services.interfaces.toolhead import Detections
from services.vision.config import load_config

from .conftest import ROOT
from .test_vision_sim_integration import DOWN, MotorFeed

pytestmark = pytest.mark.integration

P = load_config(str(ROOT / "configs/vision.toml")).vision


class Stream:
    """Every sample of one key: (receive time, decoded Detections, raw bytes); wait_for blocks on a count."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.cv = threading.Condition()
        self.items: list[tuple[float, Detections, bytes]] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        raw = s.payload.to_bytes()
        with self.cv:
            self.items.append((time.monotonic(), decode(raw, Detections), raw))
            self.cv.notify_all()

    def wait_for(self, n: int, timeout: float, what: str) -> list[tuple[float, Detections, bytes]]:
        with self.cv:
            assert self.cv.wait_for(lambda: len(self.items) >= n, timeout=timeout), \
                f"timed out waiting for {what}: {len(self.items)} of {n}"
            return list(self.items)


class SwayingFeed(MotorFeed):
    """The motor feed with the arm swaying by 1 degree: the world moves, so the simulator sends every physics
    frame (50 Hz) and the sim camera has a new world for each of its 30 frames a second (at rest it has 10)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.t0 = time.monotonic()
        super().__init__(session, key)

    @property  # type: ignore[override]
    def alpha(self) -> np.ndarray:
        return DOWN + np.radians(1.0) * np.sin(2.0 * (time.monotonic() - self.t0))

    @alpha.setter
    def alpha(self, value: np.ndarray) -> None:
        pass  # MotorFeed's initial zeros: the sway is the configuration


def _frame_rate(items: list[tuple[float, Detections, bytes]]) -> tuple[float, float]:
    """Frames the camera took per second over the window (from the messages' frame_seq), and the window (s)."""
    span = items[-1][0] - items[0][0]
    return (items[-1][1].frame_seq - items[0][1].frame_seq) / span, span


def test_only_a_viewer_costs_view_hz_and_the_task_stream_the_camera_rate(start_service, session, keys, tmp_path):
    cfg = tmp_path / "sim.toml"
    cfg.write_text((ROOT / "configs/sim.toml").read_text().replace('start_station = "home"',
                                                                   'start_station = "swab_holder"'))
    motors = SwayingFeed(session, keys.motors_state)
    view = Stream(session, keys.tool_detections_view)
    try:
        start_service("sim", cfg)
        start_service("kinematics")
        vision = start_service("vision")
        # Only the view subscribed: each frame taken is detected and sent (frame_seq one apart), view_hz of them.
        items = view.wait_for(12, 30.0, "view detections")[2:]  # the first ones may precede a tip pose
        assert any(d.detections for _, d, _ in items)
        assert all(b[1].frame_seq - a[1].frame_seq == 1 for a, b in itertools.pairwise(items)), \
            [d.frame_seq for _, d, _ in items]
        rate, span = _frame_rate(items)
        assert span > 1.0 and rate <= P.view_hz * 1.3, (rate, span)

        # The task runner's stream subscribed: frames at the camera rate, all detected; the view stays at view_hz
        # and carries some of the same messages (the same bytes, the same seq).
        full = Stream(session, keys.tool_detections)
        try:
            full.wait_for(1, 10.0, "full-rate detections")
            with view.cv:
                n_view = len(view.items)
            fitems = full.wait_for(45, 30.0, "45 full-rate detections")[1:]
            vitems = view.wait_for(n_view + 2, 10.0, "view detections beside the full stream")[n_view:]
            rate, span = _frame_rate(fitems)
            assert rate >= 2 * P.view_hz, (rate, span)  # 30 Hz when quiet; a loaded machine runs late, not thin
            assert sum(b[1].frame_seq - a[1].frame_seq == 1 for a, b in itertools.pairwise(fitems)) >= len(fitems) // 2
            vspan = vitems[-1][0] - vitems[0][0]
            assert len(vitems) <= P.view_hz * vspan + 2, (len(vitems), vspan)
            by_seq = {d.seq: raw for _, d, raw in full.wait_for(0, 0.0, "")}
            shared = [raw for _, d, raw in vitems if d.seq in by_seq]
            assert shared and all(raw == by_seq[msgspec.json.decode(raw)["seq"]] for raw in shared)
        finally:
            full.sub.undeclare()

        # Back to the viewer alone: view_hz again, every frame taken detected.
        with view.cv:
            n_view = len(view.items)
        items = view.wait_for(n_view + 10, 30.0, "view detections after the full stream")[n_view + 3:]
        assert all(b[1].frame_seq - a[1].frame_seq == 1 for a, b in itertools.pairwise(items)), \
            [d.frame_seq for _, d, _ in items]
        assert vision.stop() == 0
    finally:
        view.sub.undeclare()
        motors.close()
