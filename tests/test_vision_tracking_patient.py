"""tool/track on the simulator's moving patient (sim + kinematics + vision over Zenoh): the bite block's track
follows the true marker, 5 mm at 0.3 Hz on every axis, and through flinches of 5 mm, never gated."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh

from services.common.messages import decode
from services.interfaces.sim import WorldState
from services.interfaces.toolhead import Track, TrackState

from .conftest import ROOT
from .test_vision_sim_integration import MotorFeed
from .test_vision_tracking_service import Tracks

pytestmark = pytest.mark.integration


class Truth:
    """The bite block marker's true pose in the robot base frame, per sim/world stamp."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[int, np.ndarray]] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        w = decode(s.payload.to_bytes(), WorldState)
        base = np.asarray(w.base.pose_world).reshape(4, 4)
        (mk,) = [m for m in w.markers if m.object == "patient"]
        p = (np.linalg.inv(base) @ np.asarray(mk.pose_world).reshape(4, 4))[:3, 3]
        with self.lock:
            self.items.append((w.stamp_ns, p))

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """Linear interpolation between the world states around stamp_ns (None outside them)."""
        with self.lock:
            items = list(self.items)
        stamps = np.array([s for s, _ in items])
        i = int(np.searchsorted(stamps, stamp_ns))
        if i == 0 or i >= len(items):
            return None
        (s0, p0), (s1, p1) = items[i - 1], items[i]
        return p0 + (p1 - p0) * (stamp_ns - s0) / (s1 - s0)


# (name, the motion's settings, seconds of tracks, mean / p95 error bounds, mm). Seed 2's flinches start 5.0 and
# 10.5 s after the simulator does (services/sim/patient.PatientMotion.jerk): 4-5 mm over 0.25 s, 35 mm/s at peak.
CASES = [
    ("sway", {"jerks_per_min = 1.0": "jerks_per_min = 0.0"}, 5.0, 0.8, 1.5),
    ("flinches", {"seed = 0": "seed = 2", "jerk_mm = 3.0": "jerk_mm = 5.0",
                  "jerks_per_min = 1.0": "jerks_per_min = 10.0"}, 12.0, 0.8, 1.6),
]


@pytest.mark.parametrize(("name", "settings", "seconds", "mean_mm", "p95_mm"), CASES, ids=[c[0] for c in CASES])
def test_bite_block_track_follows_the_moving_patient(start_service, session, keys, tmp_path, name, settings, seconds,
                                                     mean_mm, p95_mm):
    sim = tmp_path / "sim.toml"
    text = (ROOT / "configs/sim.toml").read_text().replace('start_station = "home"', 'start_station = "patient"')
    motion = text.index("[sim.patient.motion]")
    head, tail = text[:motion], text[motion:]
    for old, new in (("enabled = false", "enabled = true"),
                     ("amplitude_mm = [3.0, 3.0, 3.0]", "amplitude_mm = [5.0, 5.0, 5.0]"),
                     ("frequency_hz = [0.1, 0.5]", "frequency_hz = [0.3, 0.3]"), ("drift_mm = 1.5", "drift_mm = 0.0"),
                     *settings.items()):
        assert old in tail, old  # configs/sim.toml [sim.patient.motion] as this test knows it
        tail = tail.replace(old, new, 1)
    sim.write_text(head + tail)
    vision = tmp_path / "vision.toml"
    vision.write_text((ROOT / "configs/vision.toml").read_text().replace("enabled = false", "enabled = true", 1))
    motors = MotorFeed(session, keys.motors_state)  # the straight arm of the patient station
    truth = Truth(session, keys.sim_world)
    try:
        start_service("sim", sim)
        start_service("kinematics")
        tool = start_service("vision", vision)
        tracks = Tracks(session, keys.tool_track)
        try:
            def enough() -> bool:  # `seconds` of tracks after the first second (5 s: 1.5 periods of the sway)
                got = [t for _, t in tracks.items if t.object_id == "patient"]
                return len(got) > 30 and got[-1].stamp_ns - got[30].stamp_ns > seconds * 1e9

            with tracks.cv:
                assert tracks.cv.wait_for(enough, timeout=seconds + 55.0), f"{len(tracks.items)} tracks"
                items = [t for _, t in tracks.items]
        finally:
            tracks.sub.undeclare()
        pts = [t for t in items if t.object_id == "patient"][30:]  # the first second: the filter converging
        rows = [(_p(t), truth.at(t.stamp_ns), t) for t in pts]
        rows = [r for r in rows if r[1] is not None]
        assert len(rows) > 100, len(rows)
        assert sum(r[2].state is TrackState.TRACKING for r in rows) >= 0.9 * len(rows)
        est = np.array([r[0] for r in rows])
        now = np.array([r[1] for r in rows])
        assert np.ptp(now, axis=0).min() > 5.0  # the marker really moved (base frame), on every axis
        # The robot's model error puts the whole track a constant offset from the truth (the arm holds still):
        # what tracking must get right is the motion. Errors after removing that mean offset, 3-D, mm.
        bias = (est - now).mean(axis=0)
        err = np.linalg.norm(est - now - bias, axis=1)
        assert err.mean() <= mean_mm and np.percentile(err, 95) <= p95_mm, (err.mean(), np.percentile(err, 95), bias)
        speed = np.linalg.norm(np.diff(now, axis=0), axis=1) / np.diff([r[2].stamp_ns * 1e-9 for r in rows])
        if name == "flinches":  # a flinch happened while tracked, and it never tripped the gate
            assert speed.max() > 25.0, speed.max()
        assert tool.stop() == 0
        assert ", 0 gated, 0 restarts" in tool.output(), tool.output()[-2000:]
        # (Where the marker was at the exposure is only ~0.2 mm from where it is at the publish time here: ~25 ms
        # at <= 9.4 mm/s. The latency compensation is proven with a longer latency in test_vision_tracking.py.)
        assert np.all(np.array([r[2].stamp_ns - r[2].measured_stamp_ns for r in rows]) >= 0)
    finally:
        truth.sub.undeclare()
        motors.close()


def _p(t: Track) -> np.ndarray:
    return np.asarray(t.pose_base).reshape(4, 4)[:3, 3]
