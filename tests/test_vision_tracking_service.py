"""tool/track over Zenoh (sim + kinematics + vision): tracks at the camera rate while subscribed, only when enabled."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.common.messages import decode
from services.interfaces.toolhead import Track, TrackState
from services.vision.config import load_config

from .conftest import ROOT
from .test_vision_view import Stream, SwayingFeed

pytestmark = pytest.mark.integration

P = load_config(str(ROOT / "configs/vision.toml")).vision


class Tracks:
    """Every Track sample with its receive time (wall ns); wait_for blocks on a count."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.cv = threading.Condition()
        self.items: list[tuple[int, Track]] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        t = decode(s.payload.to_bytes(), Track)
        with self.cv:
            self.items.append((time.time_ns(), t))
            self.cv.notify_all()

    def wait_for(self, n: int, timeout: float, what: str) -> list[tuple[int, Track]]:
        with self.cv:
            assert self.cv.wait_for(lambda: len(self.items) >= n, timeout=timeout), \
                f"timed out waiting for {what}: {len(self.items)} of {n}"
            return list(self.items)


def _configs(tmp_path: Path, tracking: bool) -> tuple[Path, Path]:
    sim = tmp_path / "sim.toml"
    sim.write_text((ROOT / "configs/sim.toml").read_text().replace('start_station = "home"',
                                                                   'start_station = "swab_holder"'))
    vision = tmp_path / "vision.toml"
    text = (ROOT / "configs/vision.toml").read_text()
    assert text.count("enabled = true") == 1  # [vision.tracking]'s, the only one
    vision.write_text(text.replace("enabled = true", f"enabled = {str(tracking).lower()}", 1))
    return sim, vision


def test_tracks_at_the_camera_rate_while_subscribed(start_service, session, keys, tmp_path):
    sim_cfg, vision_cfg = _configs(tmp_path, True)
    motors = SwayingFeed(session, keys.motors_state)
    try:
        start_service("sim", sim_cfg)
        start_service("kinematics")
        vision = start_service("vision", vision_cfg)
        tracks = Tracks(session, keys.tool_track)
        try:
            # Only tool/track subscribed: every frame is detected and followed by one track per object seen.
            items = tracks.wait_for(60, 30.0, "60 tracks")[10:]
            holder = [(rx, t) for rx, t in items if t.object_id == "swab_holder"]
            assert len(holder) >= 40, {t.object_id for _, t in items}
            frames = sorted({t.frame_stamp_ns for _, t in holder})
            span_s = (frames[-1] - frames[0]) * 1e-9
            assert span_s > 0 and (len(frames) - 1) / span_s >= 2 * P.view_hz, (len(frames), span_s)
            assert [t.seq for _, t in items] == list(range(items[0][1].seq, items[0][1].seq + len(items)))
            for rx, t in holder:
                # Stamped when published, after the exposure; the track's own latency is what the filter
                # predicted over (age_s), and it reached this test after its stamp.
                assert t.frame_stamp_ns <= t.stamp_ns <= rx, (t.frame_stamp_ns, t.stamp_ns, rx)
                assert t.age_s == pytest.approx((t.stamp_ns - t.measured_stamp_ns) * 1e-9, abs=1e-6)
                assert t.age_s < 0.5
            states = [t.state for _, t in holder]
            assert states.count(TrackState.TRACKING) >= len(states) * 0.8, states
            # The holder stands still while the arm sways: its filtered base-frame position holds within a
            # few tenths of a millimetre per axis, and its estimated speed stays near zero.
            pos = np.array([np.asarray(t.pose_base).reshape(4, 4)[:3, 3] for _, t in holder[10:]])
            assert np.ptp(pos, axis=0).max() < 2.0, np.ptp(pos, axis=0)
            assert max(np.linalg.norm(t.velocity_mm_s) for _, t in holder[10:]) < 10.0
            # It agrees with the detections of the same frames (within the filter's smoothing).
            dets = Stream(session, keys.tool_detections)
            try:
                got = dets.wait_for(10, 20.0, "detections")
                det_pos = {d.frame_stamp_ns: np.asarray(x.pose_base).reshape(4, 4)[:3, 3]
                           for _, d, _ in got for x in d.detections if x.object_id == "swab_holder"}
                later = tracks.wait_for(len(tracks.items) + 10, 20.0, "tracks beside detections")
                pairs = [(_p(t), det_pos[t.frame_stamp_ns]) for _, t in later
                         if t.object_id == "swab_holder" and t.frame_stamp_ns in det_pos]
                assert pairs and max(np.linalg.norm(a - b) for a, b in pairs) < 1.5
            finally:
                dets.sub.undeclare()
        finally:
            tracks.sub.undeclare()
        assert vision.stop() == 0
        assert "tracks published" in vision.output()
    finally:
        motors.close()


def _p(t: Track) -> np.ndarray:
    return np.asarray(t.pose_base).reshape(4, 4)[:3, 3]


def test_no_tracks_when_disabled(start_service, session, keys, tmp_path):
    """Tracking off (the default): tool/track subscribed costs nothing and carries nothing, detections go on."""
    sim_cfg, vision_cfg = _configs(tmp_path, False)
    motors = SwayingFeed(session, keys.motors_state)
    try:
        start_service("sim", sim_cfg)
        start_service("kinematics")
        vision = start_service("vision", vision_cfg)
        tracks = Tracks(session, keys.tool_track)
        dets = Stream(session, keys.tool_detections)
        try:
            got = dets.wait_for(30, 30.0, "30 detections")
            assert any(d.detections for _, d, _ in got)
            assert tracks.items == []
        finally:
            dets.sub.undeclare()
            tracks.sub.undeclare()
        assert vision.stop() == 0
    finally:
        motors.close()

