"""The tool-head service: camera loop (detections, JPEG frames), sensor loop (suction.py), status, inputs."""

from __future__ import annotations

import collections
import logging
import queue
import re
import threading
import time
from typing import Any

import cv2
import numpy as np
import zenoh

from services.common.bus import Node, matching, publisher_options
from services.common.clock import WallClock, make_clock
from services.common.config import resolve
from services.common.inbox import Inbox
from services.common.keys import Keys
from services.common.messages import Sequencer, encode
from services.common.rate import RateTimer
from services.common.runtime import stop_on_signals
from services.common.safety import ALIVE, SafetyInputs
from services.interfaces.toolhead import Detection, Detections, FrameHeader
from services.robot_model.robot import load_model

from .backends import BackendContext, Camera, CameraError, ToolSensor, make_camera, make_sensor
from .config import VisionConfig, VisionParams
from .detector import FiducialDetector, to_base
from .health import Health
from .link import DeviceLink
from .suction import SuctionLoop
from .tips import TipBuffer
from .tracker import Tracker
from .tracking import TrackFeed

log = logging.getLogger(__name__)

SERVICE = "vision"
AGES = re.compile(r"\d+(\.\d+)? s\b")
# A fault's appearance (or end) is published within this: the tool status is a report, not a safety input
# (the safety inputs tool/force and tool/suction/state come from the sensor loop, every reading).
STATUS_CHECK_S = 0.05


def _flat(T: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(T).reshape(-1)]


class CameraLoop:
    """Frames in; detections and JPEG frames out. A camera that stops delivering is a fault, not silence."""

    def __init__(self, p: VisionParams, node: Node, camera: Camera, detector: FiducialDetector,
                 camera_on_tip: np.ndarray, tips: TipBuffer, health: Health) -> None:
        self.p, self.node, self.camera, self.detector = p, node, camera, detector
        self.camera_on_tip, self.tips, self.health = camera_on_tip, tips, health
        self.keys = node.keys
        self._det_seq, self._frame_seq = Sequencer(), Sequencer()
        self._frame_pub: Any = None
        self._det_pub: Any = None
        self._view_pub: Any = None
        self.track: TrackFeed | None = None  # tool/track ([vision.tracking] enabled), made while subscribed
        # The last slot (of 1 / rate, counted from the loop's start) a JPEG frame / a view copy went out in:
        # both on one grid, so at equal rates a frame read for one serves the other (one render, not two).
        self._jpeg_slot = self._view_slot = -1
        self._t0 = 0.0
        # The last image and what was made of it: a still scene's camera hands the same array again.
        self._image: Any = None
        self._obs: list[Any] = []
        self._full = False  # whether the last image was searched in full
        self._dets: tuple[Any, Any, list[Detection]] = (None, None, [])  # observations, tip pose -> detections
        self.tracker = Tracker(detector, p.detector.full_frame_every)
        self._jpeg: tuple[Any, bytes | None] = (None, None)
        # Counts, logged at the end: frames taken as images, run through the detector, encoded as JPEG.
        self.taken = self.detected = self.encoded = 0

    def run(self, stop: threading.Event) -> None:
        # The registry's delivery and encoding (image/jpeg naming the FrameHeader of the attachment). Both
        # publishers are this loop's own, so it can ask Zenoh whether anyone subscribes to them (matching).
        k = self.keys
        self._frame_pub = self.node.session.declare_publisher(
            k.tool_camera_frame, **publisher_options(k.tool_camera_frame, k.prefix))
        self._det_pub = self.node.session.declare_publisher(
            k.tool_detections, **publisher_options(k.tool_detections, k.prefix))
        self._view_pub = self.node.session.declare_publisher(
            k.tool_detections_view, **publisher_options(k.tool_detections_view, k.prefix))
        if self.p.tracking.enabled:
            self.track = TrackFeed(self.p.tracking, self.node.session.declare_publisher(
                k.tool_track, **publisher_options(k.tool_track, k.prefix)), self.node.clock.now_ns)
        link = DeviceLink("camera", "frame", self.camera.connect, self.camera.disconnect, (CameraError,),
                          self.health.set_camera, self.p.frame_timeout_s)
        times: collections.deque[float] = collections.deque(maxlen=30)
        timer = RateTimer(self.p.camera_rate_hz, stop)

        def alive(now: float) -> None:
            times.append(now)
            fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
            self.health.camera_ok(fps)

        self._t0 = time.monotonic()
        try:
            while timer.wait():
                now = time.monotonic()
                # Only what someone subscribes to is made: detections at the camera rate (tool/detections,
                # the task runner while it locates), their viewers' copy at view_hz (tool/detections/view,
                # the monitor: with only it wanted a frame is taken and detected only view_hz times a
                # second), JPEG frames at frame_publish_hz. With nothing wanted the camera is still read (its
                # health and its silence fault stay live) but nothing is rendered, detected or encoded.
                want_det = matching(self._det_pub)
                # tool/track needs every frame's detections (the filter's rate is the camera's).
                want_track = self.track is not None and matching(self.track.publisher)
                view_slot = self._slot(now, self.p.view_hz)
                want_view = view_slot != self._view_slot and matching(self._view_pub)
                jpeg_slot = self._slot(now, self.p.frame_publish_hz)
                want_jpeg = jpeg_slot != self._jpeg_slot and matching(self._frame_pub)
                if not (want_det or want_view or want_jpeg or want_track):
                    if link.poll(now, lambda: True if self.camera.keep_alive() else None):
                        alive(now)
                    continue
                frame = link.poll(now, self.camera.read)
                if frame is None:
                    continue
                alive(now)
                self.taken += 1
                if want_view:
                    self._view_slot = view_slot
                if want_det or want_view or want_track:
                    self._process(frame.image, frame.stamp_ns, frame.seq, want_det, want_view, want_track)
                if want_jpeg:
                    self._jpeg_slot = jpeg_slot
                    self._publish_jpeg(frame.image, frame.stamp_ns, frame.seq)
        finally:
            link.close()
            self._frame_pub.undeclare()
            self._det_pub.undeclare()
            self._view_pub.undeclare()
            if self.track is not None:
                self.track.publisher.undeclare()
                t = self.track.tracker
                log.info("tracking: %d tracks published, %d detections accepted, %d gated, %d restarts",
                         self.track.published, t.accepted, t.gated, t.restarts)
            renders = getattr(self.camera, "renders", None)
            log.info("camera loop: %d frames taken, %s rendered, %d detected (%d searched in full, %d in windows), "
                     "%d JPEG encoded", self.taken, "-" if renders is None else renders, self.detected,
                     self.tracker.full, self.tracker.windowed, self.encoded)

    def _slot(self, now: float, hz: float) -> int:
        # A quarter camera period of slack: a tick a little early for its slot still counts in it.
        return int((now - self._t0 + 0.25 / self.p.camera_rate_hz) * hz)

    def _process(self, image: np.ndarray, stamp_ns: int, frame_seq: int, full: bool = True,
                 view: bool = False, track: bool = False) -> None:
        # A new image is searched where the tracker expects its markers; the same image again (a still
        # scene) once more in full, so what a window missed is found in the next frame, then reused.
        if image is not self._image or not self._full:
            self._obs, self._full = self.tracker.detect(image, full=image is self._image)
            self._image = image
            self.detected += 1
        obs = self._obs
        tip = self.tips.nearest(stamp_ns, int(self.p.tip_max_skew_s * 1e9))
        if tip is None:
            latest = self.tips.latest_stamp()
            why = "none received" if latest is None else f"latest is {(stamp_ns - latest) * 1e-9:+.2f} s from the frame"
            self.health.set_kinematics(f"kinematics: no tip pose within {self.p.tip_max_skew_s} s of the frame "
                                       f"({why}); detections withheld")
            if track and self.track is not None:
                self.track.frame(stamp_ns, None)  # no base-frame pose this frame: every track misses it
            return
        self.health.set_kinematics(None)
        tip_stamp, T_tip = tip
        # The same observations from the same tip pose (a still scene, an arm at rest) give the same
        # detections: only the message's stamps and sequence numbers are new.
        if self._dets[0] is not obs or not np.array_equal(self._dets[1], T_tip):
            self._dets = (obs, T_tip, [
                Detection(
                    object_id=o.object_id, marker_id=o.marker_id,
                    pose_base=_flat(to_base(T_tip, self.camera_on_tip, o.T_cam_marker)),
                    pose_camera=_flat(o.T_cam_marker), reprojection_error_px=min(o.reprojection_error_px, 10_000.0),
                    range_mm=float(np.linalg.norm(o.T_cam_marker[:3, 3])),
                )
                for o in obs
            ])
        dets = self._dets[2]
        if full or view:  # (with only tool/track wanted, no Detections message is made)
            # One message, the same bytes on both keys: the view's seq skips the full stream's frames it omits.
            data = encode(Detections(
                stamp_ns=stamp_ns, seq=self._det_seq.next(), frame_stamp_ns=stamp_ns, frame_seq=frame_seq,
                tip_stamp_ns=tip_stamp, camera=self.p.camera_name, detections=dets,
            ))
            if full:
                self._det_pub.put(data)
            if view:
                self._view_pub.put(data)
        if track and self.track is not None:
            self.track.frame(stamp_ns, dets)

    def _publish_jpeg(self, image: np.ndarray, stamp_ns: int, frame_seq: int) -> None:
        if self._jpeg[0] is not image:
            # Always a three-channel JPEG, whatever the camera delivers (a grey frame is the same picture).
            bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.p.jpeg_quality])
            self._jpeg = (image, buf.tobytes() if ok else None)
            self.encoded += 1
        data = self._jpeg[1]
        if data is None:
            log.warning("JPEG encoding failed for frame %d", frame_seq)
            return
        h, w = image.shape[:2]
        header = FrameHeader(stamp_ns=stamp_ns, seq=self._frame_seq.next(), frame_seq=frame_seq, width_px=w,
                             height_px=h, camera=self.p.camera_name)
        self._frame_pub.put(data, attachment=encode(header))


class VisionService:
    """Main thread: routes the inbox (tip poses, heartbeats, tokens, suction queries), publishes the status."""

    def __init__(self, cfg: VisionConfig, node: Node, camera: Camera, sensor: ToolSensor,
                 detector: FiducialDetector, camera_on_tip: np.ndarray) -> None:
        self.p = cfg.vision
        self.node = node
        # Stamps are compared with the local clock only when it is the wall clock: a simulated clock is
        # driven by whoever owns it, and nothing drives this service's.
        window_ns = int(self.p.stamp_window_s * 1e9) if isinstance(node.clock, WallClock) else None
        self.tips = TipBuffer(node.clock, window_ns, self.p.stamp_window_s)
        self.health = Health(self.p.camera_name, type(camera).__name__, type(sensor).__name__,
                             self.p.frame_timeout_s, self.p.reading_timeout_s)
        self.safety = SafetyInputs(node, self.p.deadman_s, log)
        self.camera_loop = CameraLoop(self.p, node, camera, detector, camera_on_tip, self.tips, self.health)
        self.suction = SuctionLoop(self.p, node, sensor, self.health, self.safety)
        self._status_seq = Sequencer()
        self.inbox = Inbox(node, {ALIVE: self.safety.on_token, "suction": self._on_suction, "clear": self._on_clear},
                           log)

    def declare(self) -> None:
        k = self.node.keys
        # E-stop and heartbeats raw (services/common/safety.py): the sensor loop takes the e-stop flag.
        self.safety.declare()
        self.node.on_sample(k.kinematics_state, self.tips.on_sample)  # raw: decoded by the camera thread
        self.node.queryable(k.tool_suction_cmd, "suction")
        self.node.queryable(k.safety_clear, "clear")  # the operator's clear of the suction's e-stop latch

    def run(self, stop: threading.Event) -> None:
        threads = [threading.Thread(target=self.camera_loop.run, args=(stop,), name="camera", daemon=True),
                   threading.Thread(target=self.suction.run, args=(stop,), name="sensor", daemon=True)]
        for t in threads:
            t.start()
        next_status, last_sent = 0.0, None
        next_check = time.monotonic()
        try:
            while not stop.is_set():
                # Inputs are routed as they arrive (a suction command reaches the sensor loop at once); the
                # health is looked at every STATUS_CHECK_S, not on a 100 Hz poll.
                wait = next_check - time.monotonic()
                if wait > 0.0:
                    self.inbox.pump(timeout_s=wait)
                    continue
                self.inbox.pump()
                now = time.monotonic()
                next_check = max(next_check + STATUS_CHECK_S, now)
                status = self.health.status(self.node.clock.now_ns(), 0)
                # A change is a new problem or one gone, not an age that grew ("no frame for 1.2 s").
                key = (status.state, AGES.sub("", status.fault or ""))
                if now >= next_status or key != last_sent:
                    status.seq = self._status_seq.next()
                    self.node.publish(self.node.keys.tool_status, status)
                    if key != last_sent:
                        level = logging.WARNING if status.fault else logging.INFO
                        log.log(level, "tool status %s: %s", status.state.value, status.fault)
                    next_status, last_sent = now + 1.0 / self.p.status_hz, key
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=5.0)

    def _on_suction(self, query: zenoh.Query) -> None:
        try:
            self.suction.commands.put_nowait(query)
        except queue.Full:
            self.node.reply_error(query, None, "busy", "too many suction commands queued")
            query.drop()

    def _on_clear(self, query: zenoh.Query) -> None:
        try:
            self.suction.clears.put_nowait(query)
        except queue.Full:
            self.suction.clear_intake.refuse(query, None, "busy", "too many clears queued; nothing was cleared")


def main(cfg: VisionConfig, config_path: str = "configs/vision.toml") -> None:
    p = cfg.vision
    # OpenCV's own worker threads gain nothing on 640x480 frames and cost a quarter more CPU per frame
    # (render + detect + JPEG: 5.3 -> 4.0 ms of CPU, the same wall time): the camera loop is the parallelism.
    cv2.setNumThreads(1)
    model = load_model(resolve(config_path, p.robot))
    stop = threading.Event()
    stop_on_signals(stop)
    node = Node(SERVICE, cfg.bus, make_clock(p.clock))
    try:
        ctx = BackendContext(node.session, Keys(cfg.bus.prefix), node.clock)
        camera = make_camera(p.camera, p.intrinsics, p.detector.dictionary, ctx)
        sensor = make_sensor(p.sensor, ctx)
        detector = FiducialDetector(p.intrinsics, p.detector, {mk.id: mk for mk in p.markers})
        svc = VisionService(cfg, node, camera, sensor, detector, model.camera)
        svc.declare()
        node.announce()
        log.info("tool head up (camera %s, sensor %s)", type(camera).__name__, type(sensor).__name__)
        svc.run(stop)
    finally:
        node.close()
        log.info("tool head stopped")
