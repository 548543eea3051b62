"""The `opencv` camera on a video file the test writes, and the vision service with opencv + serial backends."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.common.clock import WallClock
from services.common.keys import Keys
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.kinematics import KinematicsState
from services.interfaces.toolhead import Detections, Health, SuctionCmd, SuctionState, ToolStatus
from services.robot_model import model as m
from services.robot_model.robot import load_model
from services.station import geometry as g
from services.vision.backends import BackendContext, CameraError, make_camera
from services.vision.config import Intrinsics, OpenCvCameraConfig, RenderParams
from services.vision.render import MarkerRenderer, MarkerView

from .conftest import ROOT
from .test_vision_suction import CLIENT, Latest, suction
from .toolhead_emulator import ToolheadEmulator

MODEL = load_model(ROOT / "configs/robot.toml")
INTR = Intrinsics()
MARKER = g.transform(np.diag([1.0, -1.0, -1.0]), [10.0, -5.0, 150.0])  # tube_rack marker, camera frame


def write_video(path: Path, frames: int, fps: float = 15.0, size: tuple[int, int] = (640, 480)) -> None:
    renderer = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(seed=9))
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert out.isOpened()
    try:
        for k in range(frames):
            img = renderer.render([MarkerView(2, 30.0, MARKER)], k / fps)
            out.write(img if size == (640, 480) else cv2.resize(img, size))
    finally:
        out.release()


def camera(source: str, **kw: object):
    ctx = BackendContext(session=None, keys=Keys("swab"), clock=WallClock())  # type: ignore[arg-type]
    return make_camera(OpenCvCameraConfig(source=source, **kw), INTR, "DICT_4X4_50", ctx)  # type: ignore[arg-type]


def test_opencv_backend_reads_paces_and_ends(tmp_path: Path):
    video = tmp_path / "clip.avi"
    write_video(video, 5)
    cam = camera(str(video), fps=200.0)
    cam.connect()
    try:
        got = []
        deadline = time.monotonic() + 3.0
        with pytest.raises(CameraError, match="end of video file after 5 frames"):
            while time.monotonic() < deadline:
                f = cam.read()
                if f is not None:
                    got.append(f)
        assert [f.seq for f in got] == [1, 2, 3, 4, 5] and got[0].image.shape == (480, 640, 3)
        assert all(a.stamp_ns < b.stamp_ns for a, b in itertools.pairwise(got))
    finally:
        cam.disconnect()
    looped = camera(str(video), fps=500.0, loop=True)
    looped.connect()
    n = 0
    deadline = time.monotonic() + 3.0
    while n < 12 and time.monotonic() < deadline:
        n += looped.read() is not None
    looped.disconnect()
    assert n == 12
    small = tmp_path / "small.avi"
    write_video(small, 2, size=(320, 240))
    cam = camera(str(small))
    cam.connect()
    with pytest.raises(CameraError, match="320x240"):
        while cam.read() is None:
            pass
    cam.disconnect()
    with pytest.raises(CameraError, match="cannot open"):
        camera(str(tmp_path / "missing.avi")).connect()


def video_config(tmp_path: Path, video: Path, port: str, loop: bool = False) -> Path:
    """configs/vision.toml with the opencv camera on `video` and the serial board on `port`."""
    cfg = tmp_path / "vision.toml"
    text = (ROOT / "configs/vision.toml").read_text()
    head, tail = text.split("[vision.camera]", 1)
    tail = tail.split("[vision.intrinsics]", 1)[1]
    sensor_at = tail.index("[vision.sensor]")
    cfg.write_text(head + f'[vision.camera]\ntype = "opencv"\nsource = "{video}"\nloop = {str(loop).lower()}\n\n'
                   '[vision.intrinsics]' + tail[:sensor_at] + f'[vision.sensor]\ntype = "serial"\nport = "{port}"\n'
                   + 'reply_timeout_s = 0.02\nmax_failures = 3\n')
    return cfg


def tip_state(seq: int, stamp_ns: int, tip: np.ndarray) -> bytes:
    return encode(KinematicsState(
        stamp_ns=stamp_ns, seq=seq, source_seq=seq, alpha_rad=[0.0, 0.785, 0.0, 0.785], cable_mm=[100.0] * 8,
        tip_pose=[float(v) for v in tip.reshape(-1)], tool_pose=[0.0] * 16, backbone_mm=[],
        section_end_index=[0, 0, 0, 0], cable_residual_mm=0.0))


@pytest.mark.integration
def test_vision_service_with_video_and_serial_board(start_service, session, keys, tmp_path: Path):
    video = tmp_path / "clip.avi"
    write_video(video, 45)  # 3 s at 15 fps
    board = ToolheadEmulator()
    cfg = video_config(tmp_path, video, board.port)
    tip = m.fk(MODEL, np.radians([0.0, 45.0, 0.0, 45.0]))
    stop = threading.Event()
    kin = session.declare_publisher(keys.kinematics_state)

    def publish_tip() -> None:
        seq = 0
        while not stop.wait(0.02):
            kin.put(tip_state(seq, time.time_ns(), tip))
            seq += 1

    feeder = threading.Thread(target=publish_tip, daemon=True)
    feeder.start()
    dets = Latest(session, keys.tool_detections, Detections)
    states = Latest(session, keys.tool_suction_state, SuctionState)
    status = Latest(session, keys.tool_status, ToolStatus)
    token = session.liveliness().declare_token(keys.alive(CLIENT))
    try:
        start_service("vision", cfg)
        d = dets.wait(lambda x: bool(x.detections), 10.0, "a detection from the video")
        det = d.detections[0]
        assert det.object_id == "tube_rack" and det.marker_id == 2
        # MJPG compression on top of rendering: still within a millimetre at 150 mm.
        assert np.linalg.norm(np.reshape(det.pose_camera, (4, 4))[:3, 3] - MARKER[:3, 3]) < 1.0
        np.testing.assert_allclose(np.reshape(det.pose_base, (4, 4)),
                                   tip @ MODEL.camera @ np.reshape(det.pose_camera, (4, 4)), atol=1e-6)
        states.wait(lambda s: abs(s.pressure_kpa) < 1.0, 5.0, "a suction state from the board")
        board.sealed = True
        assert suction(session, keys, "on-1", SuctionCmd.ON).pump_on
        states.wait(lambda s: s.sealed, 5.0, "sealed")
        e = _raw(session, keys.tool_suction_cmd, b'{"id":"q","stamp_ns":1,"seq":0,"cmd":"blow"}')
        assert e.id == "q" and e.error.code == "invalid_message" and "$.cmd" in e.error.message
        board.mode = "silent"  # the board stops answering
        s = status.wait(lambda s: "stopped answering" in (s.fault or ""), 5.0, "sensor fault")
        assert s.state is Health.FAULT and not s.sensor_ok
        n = states.count
        err = _raw(session, keys.tool_suction_cmd, encode_cmd("on-2"))
        assert err.error.code == "sensor_fault" and err.id == "on-2"
        assert states.count == n, "no suction state without answers from the board"
        # The clip ends: a camera fault that says so.
        s = status.wait(lambda s: "end of video file" in (s.fault or ""), 10.0, "camera fault")
        assert not s.camera_ok
    finally:
        stop.set()
        feeder.join()
        kin.undeclare()
        for sub in (dets, states, status):
            sub.close()
        token.undeclare()
        board.close()


def encode_cmd(rid: str) -> bytes:
    from services.interfaces.toolhead import SuctionCommand

    return encode(SuctionCommand(id=rid, stamp_ns=time.time_ns(), seq=0, cmd=SuctionCmd.ON, client=CLIENT))


def _raw(session, key: str, payload: bytes) -> ErrorReply:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None, replies
    return decode(replies[0].err.payload.to_bytes(), ErrorReply)


@pytest.mark.integration
def test_tip_poses_outside_the_stamp_window_are_rejected(start_service, session, keys, tmp_path: Path):
    """Tip poses stamped 5 s off the local clock never pair with a frame; the rejections log is throttled."""
    video = tmp_path / "clip.avi"
    write_video(video, 30)
    board = ToolheadEmulator()
    cfg = video_config(tmp_path, video, board.port, loop=True)
    tip = m.fk(MODEL, np.radians([0.0, 45.0, 0.0, 45.0]))
    offset_ns = [-5_000_000_000]
    sent = [0]
    stop = threading.Event()
    kin = session.declare_publisher(keys.kinematics_state)

    def publish_tip() -> None:
        while not stop.wait(0.02):
            # The frame's own stamp is the local clock: a skewed producer stamps its poses 5 s off.
            kin.put(tip_state(sent[0], time.time_ns() + offset_ns[0], tip))
            sent[0] += 1

    feeder = threading.Thread(target=publish_tip, daemon=True)
    dets = Latest(session, keys.tool_detections, Detections)
    status = Latest(session, keys.tool_status, ToolStatus)
    try:
        sp = start_service("vision", cfg)
        feeder.start()
        s = status.wait(lambda s: s.camera_ok and "no tip pose" in (s.fault or ""), 10.0, "frames without tip poses")
        assert "none received" in (s.fault or ""), s.fault  # the skewed poses were never kept
        n0 = sent[0]
        status.wait(lambda s: True, 5.0, "two more seconds of skewed poses", after=status.count + 4)
        assert sent[0] - n0 >= 40 and dets.count == 0
        lines = [ln for ln in sp.output().splitlines() if "outside the stamp window" in ln]
        assert lines and "s from the local clock (window +-1.0 s)" in lines[-1], lines[-1:]
        assert len(lines) <= 6 < sent[0] / 4, (len(lines), sent[0])  # one line a second, with the count
        offset_ns[0] = 0
        dets.wait(lambda d: bool(d.detections), 10.0, "detections once the stamps are right")
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join()
        kin.undeclare()
        for sub in (dets, status):
            sub.close()
        board.close()
