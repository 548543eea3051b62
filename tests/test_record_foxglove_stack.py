"""The Foxglove channels of a recording of the real simulated stack: camera frames and frames vs the sim's truth."""

from __future__ import annotations

import base64
import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from services.common.bus import BusConfig, open_session
from services.common.keys import Keys
from services.common.messages import decode
from services.interfaces.sim import WorldState
from services.interfaces.toolhead import FrameHeader
from services.record.recorder import Recorder

from .conftest import free_port
from .stack_util import config_dir, up
from .test_record_foxglove import rot_of


class Seen:
    """What this session saw on the recorded keys (camera headers by image: a still scene's frames share one
    JPEG, so several), and the last world state."""

    def __init__(self, session: zenoh.Session, keys: Keys, recorded: list[str]) -> None:
        self.cv = threading.Condition()
        self.n: dict[str, int] = dict.fromkeys(recorded, 0)
        self.headers: dict[bytes, list[FrameHeader]] = {}
        self.world: WorldState | None = None
        self.keys = keys
        self.subs = [session.declare_subscriber(k, self._on) for k in recorded]
        self.subs.append(session.declare_subscriber(keys.sim_world, self._on_world))

    def _on(self, s: zenoh.Sample) -> None:
        key, data = str(s.key_expr), s.payload.to_bytes()
        with self.cv:
            self.n[key] += 1
            if key == self.keys.tool_camera_frame and s.attachment is not None:
                self.headers.setdefault(data, []).append(decode(s.attachment.to_bytes(), FrameHeader))
            self.cv.notify_all()

    def _on_world(self, s: zenoh.Sample) -> None:
        with self.cv:
            self.world = decode(s.payload.to_bytes(), WorldState)
            self.cv.notify_all()

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


def metres(pose_mm: list[float]) -> np.ndarray:
    T = np.reshape(pose_mm, (4, 4)).copy()
    T[:3, 3] /= 1000.0
    return T


def matrix(tf: dict[str, Any]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_of(tf["rotation"])
    T[:3, 3] = [tf["translation"][a] for a in "xyz"]
    return T


@pytest.fixture
def stack(tmp_path: Path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    st = up(config_dir(tmp_path, services=["sim", "platform", "kinematics", "motors", "vision"]), ep,
            tmp_path / "logs")
    session = open_session(BusConfig(connect=[ep]))
    try:
        yield session
    finally:
        session.close()
        codes = st.stop()
        assert all(c == 0 for c in codes.values()), codes


def test_stack_recording_shows_the_camera_and_the_frames_of_the_sim(stack: zenoh.Session, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    session, keys, path = stack, Keys("swab"), tmp_path / "stack.mcap"
    recorded = [keys.kinematics_state, keys.base_state, keys.tool_camera_frame]
    # The recorder subscribes first, so the router knows it before the test's own subscriber; the wait asks for
    # one frame more than the file must hold (the first may still race the two subscriptions).
    rec = Recorder(session, path, keys=recorded, queries=False, liveliness=False, token=False).start()
    seen = Seen(session, keys, recorded)
    try:
        with seen.cv:
            assert seen.cv.wait_for(lambda: seen.n[keys.tool_camera_frame] >= 4 and seen.world is not None
                                    and seen.n[keys.base_state] > 0 and seen.n[keys.kinematics_state] > 0, 60), seen.n
            total, world = sum(seen.n.values()), seen.world
        replies = list(session.get(f"{keys.record_status}?received={total};timeout=10", timeout=12))
        assert replies and replies[0].ok is not None
        assert json.loads(replies[0].ok.payload.to_bytes())["written"] >= total
    finally:
        rec.stop()
        seen.close()
    assert world is not None and not world.base.moving
    with path.open("rb") as f:
        msgs = [(ch.topic, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages() if ch.topic[0] == "/"]

    # Every image is a frame the vision service published, stamped with its FrameHeader (when it was taken).
    imgs = [d for t, d in msgs if t == "/camera"]
    assert len(imgs) >= 3
    for d in imgs:
        headers = seen.headers[base64.b64decode(d["data"])]
        stamps = [{"sec": h.stamp_ns // 10**9, "nsec": h.stamp_ns % 10**9} for h in headers]
        assert d["timestamp"] in stamps

    # world -> base (station pose + stage offset) is the simulator's true base pose.
    last: dict[str, dict[str, Any]] = {}
    for t, d in msgs:
        if t == "/tf":
            last.update({x["child_frame_id"]: x for x in d["transforms"]})
    assert set(last) == {"base", "tip", "tool", "camera"}
    W_base = matrix(last["base"])
    np.testing.assert_allclose(W_base, metres(world.base.pose_world), atol=1e-9)
    # The chain world -> base -> tip -> camera lands where the simulator's camera is (the controller's model
    # of the robot against the true robot: equal at the straight home pose up to the sim's model error).
    W_cam = W_base @ matrix(last["tip"]) @ matrix(last["camera"])
    true_cam = metres(world.robot.camera_pose_world)
    err_mm = float(np.linalg.norm(W_cam[:3, 3] - true_cam[:3, 3]) * 1000)
    err_deg = float(np.degrees(np.arccos(np.clip((np.trace(W_cam[:3, :3].T @ true_cam[:3, :3]) - 1) / 2, -1, 1))))
    with capsys.disabled():
        print(f"\nfoxglove /tf camera vs sim truth: {err_mm:.3f} mm, {err_deg:.3f} deg "
              f"({len(imgs)} images, {seen.n[keys.kinematics_state]} kinematics states)")
    assert err_mm < 2.0 and err_deg < 1.0
