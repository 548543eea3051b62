"""Sim + platform + kinematics + vision as processes over Zenoh, with the motor state published by the test."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import cv2
import numpy as np
import pytest
import zenoh

from services.common.bus import RequestError, request
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.motors import MotorReading, MotorState, MotorStatus
from services.interfaces.platform import BaseCmd, BaseReply, BaseRequest
from services.interfaces.sim import SwabStatus, WorldState
from services.interfaces.toolhead import (
    Detections,
    ForceReading,
    FrameHeader,
    Health,
    SuctionCmd,
    SuctionCommand,
    SuctionReply,
    SuctionState,
    ToolStatus,
)
from services.robot_model import model as m
from services.robot_model.robot import load_model
from services.station import geometry as g

from .clients import Heartbeats
from .conftest import ROOT

pytestmark = pytest.mark.integration

MODEL = load_model(ROOT / "configs/robot.toml")
DOWN = np.radians([0.0, 45.0, 0.0, 45.0])
T = TypeVar("T")


class Latest(Generic[T]):
    """Decoded samples of one key; wait() blocks until a predicate holds for the newest one."""

    def __init__(self, session: zenoh.Session, key: str, typ: type[T], raw: bool = False) -> None:
        self.cv = threading.Condition()
        self.items: list[Any] = []
        self.count = 0
        self.typ, self.raw = typ, raw
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        item: Any = s if self.raw else decode(s.payload.to_bytes(), self.typ)
        if self.raw:
            item = (decode(s.attachment.to_bytes(), self.typ), s.payload.to_bytes())  # type: ignore[union-attr]
        with self.cv:
            self.items.append(item)
            self.count += 1
            del self.items[:-50]
            self.cv.notify_all()

    def wait(self, pred: Callable[[Any], bool], timeout: float, what: str) -> Any:
        with self.cv:
            ok = self.cv.wait_for(lambda: bool(self.items) and pred(self.items[-1]), timeout=timeout)
            assert ok, f"timed out waiting for {what}; last: {self.items[-1] if self.items else None}"
            return self.items[-1]


class MotorFeed:
    """Publishes a motor state for the current configuration at 50 Hz, like the motors service."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.pub = session.declare_publisher(key)
        self.alpha = np.zeros(4)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop.wait(0.02):
            cables = m.cable_lengths(MODEL, self.alpha)
            readings = [MotorReading(name=f"m{i}", cable=f"c{i + 1}", position_steps=0, cable_mm=float(c),
                                     velocity_mm_s=0.0, target_mm=float(c), following_error_mm=0.0)
                        for i, c in enumerate(cables)]
            self.pub.put(encode(MotorState(stamp_ns=time.time_ns(), seq=seq, status=MotorStatus.IDLE, homed=True,
                                           motors=readings)))
            seq += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.pub.undeclare()


def _base(session: zenoh.Session, keys: Any, rid: str, **kw: Any) -> BaseReply:
    """The base stage through the platform service, as the commanding client "test"."""
    return request(session, keys.base_cmd, BaseRequest(id=rid, stamp_ns=time.time_ns(), seq=0, client="test", **kw),
                   BaseReply, timeout_s=10.0)


def _suction(session: zenoh.Session, keys: Any, rid: str, cmd: SuctionCmd) -> SuctionReply:
    return request(session, keys.tool_suction_cmd, SuctionCommand(id=rid, stamp_ns=time.time_ns(), seq=0, cmd=cmd,
                                                                   client="test"),
                   SuctionReply, timeout_s=5.0)


def _raw_error(session: zenoh.Session, key: str, payload: bytes) -> ErrorReply:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None, replies
    return decode(replies[0].err.payload.to_bytes(), ErrorReply)


def test_sim_and_tool_head_over_zenoh(start_service, session, keys, tmp_path):
    cfg = tmp_path / "sim.toml"
    cfg.write_text((ROOT / "configs/sim.toml").read_text()
                   .replace('start_station = "home"', 'start_station = "swab_holder"')
                   .replace("transfer_speed_mm_s = 250.0", "transfer_speed_mm_s = 500.0"))
    world = Latest(session, keys.sim_world, WorldState)
    dets = Latest(session, keys.tool_detections, Detections)
    frames = Latest(session, keys.tool_camera_frame, FrameHeader, raw=True)
    suction = Latest(session, keys.tool_suction_state, SuctionState)
    force = Latest(session, keys.tool_force, ForceReading)
    status = Latest(session, keys.tool_status, ToolStatus)
    motors = MotorFeed(session, keys.motors_state)
    commander = Heartbeats(session, keys, "test")
    try:
        motors.alpha = DOWN.copy()
        sim = start_service("sim", cfg)
        start_service("platform")
        start_service("kinematics")
        start_service("vision")
        assert _base(session, keys, "b0", cmd=BaseCmd.ENABLE).result == "enabled"

        # Localisation: the holder's marker, in the robot base frame, against the simulator's truth.
        d = dets.wait(lambda x: any(e.object_id == "swab_holder" for e in x.detections), 15.0, "holder detection")
        det = next(e for e in d.detections if e.object_id == "swab_holder")
        w = world.wait(lambda x: x.robot.motor_stamp_ns > 0, 5.0, "world with the robot pose")
        marker_w = next(mk for mk in w.markers if mk.object == "swab_holder").pose_world
        truth = g.inv(g.unflat(w.base.pose_world)) @ g.unflat(marker_w)
        err = float(np.linalg.norm(np.reshape(det.pose_base, (4, 4))[:3, 3] - truth[:3, 3]))
        # Detection error plus the controller model's own ~1 mm error (the sim's reality differs).
        assert err < 3.0, err
        print(f"holder marker in the base frame: {err:.2f} mm from the truth at {det.range_mm:.0f} mm")
        assert d.frame_stamp_ns == d.stamp_ns and d.tip_stamp_ns > 0 and det.reprojection_error_px < 1.0
        header, jpeg = frames.wait(lambda x: True, 5.0, "a JPEG frame")
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (header.height_px, header.width_px, 3) == (480, 640, 3)
        status.wait(lambda s: s.state is Health.OK, 5.0, "tool status ok")

        # Seal: the stage brings slot 2's handle 1 mm into the cup of the nominal configuration.
        rep = _base(session, keys, "b1", cmd=BaseCmd.MOVE, delta_mm=[25.0, 21.0, 0.0], speed_mm_s=100.0, wait=True)
        assert rep.id == "b1" and rep.result == "arrived" and rep.offset_mm == pytest.approx([25.0, 21.0, 0.0])
        force.wait(lambda f: f.force_n > 0.2, 5.0, "cup pressing on the handle")
        rep_s = _suction(session, keys, "s-on", SuctionCmd.ON)
        assert rep_s.id == "s-on" and rep_s.pump_on and not rep_s.vent_open
        st = suction.wait(lambda s: s.sealed, 5.0, "sealed")
        assert st.pressure_kpa <= -30.0
        world.wait(lambda x: x.tool.holding == "s3", 5.0, "swab s3 held")
        _base(session, keys, "b2", cmd=BaseCmd.MOVE, delta_mm=[0.0, -60.0, 0.0], speed_mm_s=100.0, wait=True)
        w = world.wait(lambda x: x.tool.holding == "s3" and not x.base.moving, 5.0, "lifted")
        s3 = next(s for s in w.swabs if s.id == "s3")
        assert s3.pose_world[11] == pytest.approx(905.0 + 60.0, abs=2.0)  # handle end z, mm
        _suction(session, keys, "s-vent", SuctionCmd.VENT)
        suction.wait(lambda s: not s.sealed and s.pressure_kpa > -3.0, 5.0, "vented")
        w = world.wait(lambda x: x.tool.holding is None, 5.0, "released")
        assert next(s for s in w.swabs if s.id == "s3").status is SwabStatus.DROPPED

        # Bad commands: each an error reply that names the problem.
        e = _raw_error(session, keys.tool_suction_cmd, b'{"id":"x1","stamp_ns":1,"seq":0,"cmd":"suck"}')
        assert e.id == "x1" and e.error.code == "invalid_message" and "cmd" in e.error.message
        e = _raw_error(session, keys.tool_suction_cmd, b"{not json")
        assert e.id is None and e.error.code == "malformed"
        with pytest.raises(RequestError) as ei:
            _base(session, keys, "b3", cmd=BaseCmd.GOTO, station="kitchen")
        assert ei.value.code == "unknown_station" and "tube_rack" in ei.value.message
        with pytest.raises(RequestError) as ei:
            _base(session, keys, "b4", cmd=BaseCmd.MOVE, delta_mm=[0.0, 0.0, 400.0])
        assert ei.value.code == "out_of_range"
        rep = _base(session, keys, "b5", cmd=BaseCmd.GOTO, station="tube_rack", wait=True)
        assert rep.result == "arrived" and rep.station == "tube_rack"
        # A waiting move answered by a stop: the reply says so and the stage is where it stopped.
        waiting: list[BaseReply] = []
        mover = threading.Thread(target=lambda: waiting.append(_base(
            session, keys, "b6", cmd=BaseCmd.MOVE, delta_mm=[0.0, 100.0, 0.0], speed_mm_s=20.0, wait=True)))
        t_start = time.time_ns()  # the goto has arrived: any later state that moves is this move
        mover.start()
        world.wait(lambda x: x.base.moving and x.stamp_ns > t_start, 5.0, "the stage moving")
        assert _base(session, keys, "b7", cmd=BaseCmd.STOP).result == "stopped"
        mover.join(10.0)
        assert waiting and waiting[0].id == "b6" and waiting[0].result == "stopped" and not waiting[0].moving
        assert 0.0 < waiting[0].offset_mm[1] < 100.0

        # The simulator goes away: no frames, no readings -> fault, and no stale values keep coming.
        assert sim.stop() == 0
        s = status.wait(lambda s: s.state is Health.FAULT and not s.camera_ok and not s.sensor_ok, 5.0, "fault")
        assert "camera: no frame" in (s.fault or "") and "sensor: no reading" in (s.fault or "")
        n, seq = suction.count, s.seq
        status.wait(lambda x: x.seq >= seq + 1, 2.0, "the next status")
        assert suction.count == n, "suction states kept coming without a sensor"
    finally:
        commander.close()
        motors.close()
        for sub in (world, dets, frames, suction, force, status):
            sub.sub.undeclare()


def _counts(output: str) -> tuple[int, int, int, int]:
    import re

    m_ = re.search(r"camera loop: (\d+) frames taken, (\d+) rendered, (\d+) detected "
                   r"\(\d+ searched in full, \d+ in windows\), (\d+) JPEG encoded", output)
    assert m_, output[-2000:]
    taken, rendered, detected, encoded = (int(v) for v in m_.groups())
    return taken, rendered, detected, encoded


def test_tool_head_makes_only_what_is_subscribed_and_reuses_a_still_scene(start_service, session, keys, tmp_path):
    """Nobody subscribed to detections or frames: the camera is read (status ok, no silence fault) but nothing is
    rendered, detected or encoded. With a subscriber, a still scene is rendered about once per static_refresh_s
    and its detections repeat frame after frame with their own stamps."""
    cfg = tmp_path / "sim.toml"
    cfg.write_text((ROOT / "configs/sim.toml").read_text().replace('start_station = "home"',
                                                                   'start_station = "swab_holder"'))
    status = Latest(session, keys.tool_status, ToolStatus)
    motors = MotorFeed(session, keys.motors_state)
    try:
        motors.alpha = DOWN.copy()
        start_service("sim", cfg)
        start_service("kinematics")
        vision = start_service("vision")
        first = status.wait(lambda s: s.state is Health.OK and s.camera_ok, 15.0, "tool status ok")
        # Past the 1 s frame timeout with nobody wanting an image: still ok, frames still arriving.
        st = status.wait(lambda s: s.stamp_ns > first.stamp_ns + 1_500_000_000, 5.0, "a status 1.5 s later")
        assert st.state is Health.OK and st.camera_ok and st.frame_age_s is not None and st.frame_age_s < 1.0, st
        assert vision.stop() == 0
        taken, rendered, detected, encoded = _counts(vision.output())
        assert (taken, rendered, detected, encoded) == (0, 0, 0, 0)

        dets = Latest(session, keys.tool_detections, Detections)
        try:
            vision = start_service("vision")
            d0 = dets.wait(lambda x: any(e.object_id == "swab_holder" for e in x.detections), 15.0, "a detection")
            dets.wait(lambda x: x.frame_seq >= d0.frame_seq + 20, 10.0, "20 more frames")
            with dets.cv:
                seen = [d for d in dets.items if d.detections]
            pairs = list(itertools.pairwise(seen))
            assert all(b.frame_stamp_ns > a.frame_stamp_ns and b.seq > a.seq for a, b in pairs)
            # The same image again: the same marker poses, to the last bit, under new stamps.
            assert any(a.detections[0].pose_camera == b.detections[0].pose_camera for a, b in pairs)
        finally:
            dets.sub.undeclare()
        assert vision.stop() == 0
        taken, rendered, detected, encoded = _counts(vision.output())
        # A still image is searched at most twice: in the tracker's windows when new, once in full after.
        assert taken >= 20 and rendered < taken / 3 and rendered <= detected <= 2 * rendered, (taken, rendered,
                                                                                            detected)
    finally:
        motors.close()
        status.sub.undeclare()
