"""The tool-head service: camera loop (detections, JPEG frames), sensor loop (suction, force), status."""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from typing import Any

import cv2
import numpy as np
import zenoh

from services.common.bus import Node, RequestFailed
from services.common.clock import make_clock
from services.common.config import resolve
from services.common.keys import Keys
from services.common.messages import CodecError, Sequencer, decode, encode
from services.common.rate import RateTimer
from services.common.runtime import stop_on_signals
from services.kinematics.messages import KinematicsState
from services.kinematics.robot import load_model

from .backends import BackendContext, Camera, CameraError, SensorError, ToolSensor, make_camera, make_sensor
from .config import VisionConfig, VisionParams
from .detector import FiducialDetector, to_base
from .health import Health
from .messages import (
    Detection,
    Detections,
    ForceReading,
    FrameHeader,
    SuctionCommand,
    SuctionReply,
    SuctionState,
)

log = logging.getLogger(__name__)

SERVICE = "vision"
RECONNECT_S = 1.0


def _flat(T: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(T).reshape(-1)]


class TipBuffer:
    """Recent tip poses by stamp, so each frame is paired with the tip pose of its own moment."""

    def __init__(self, n: int = 256) -> None:
        self._buf: collections.deque[tuple[int, np.ndarray]] = collections.deque(maxlen=n)
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, tip: np.ndarray) -> None:
        with self._lock:
            self._buf.append((stamp_ns, tip))

    def nearest(self, stamp_ns: int, max_skew_ns: int) -> tuple[int, np.ndarray] | None:
        with self._lock:
            if not self._buf:
                return None
            best = min(self._buf, key=lambda e: abs(e[0] - stamp_ns))
        return best if abs(best[0] - stamp_ns) <= max_skew_ns else None

    def latest_stamp(self) -> int | None:
        with self._lock:
            return self._buf[-1][0] if self._buf else None


class CameraLoop:
    """Frames in; detections and JPEG frames out. A camera that stops delivering is a fault, not silence."""

    def __init__(self, p: VisionParams, node: Node, camera: Camera, detector: FiducialDetector,
                 camera_on_tip: np.ndarray, tips: TipBuffer, health: Health) -> None:
        self.p, self.node, self.camera, self.detector = p, node, camera, detector
        self.camera_on_tip, self.tips, self.health = camera_on_tip, tips, health
        self.keys = node.keys
        self._det_seq, self._frame_seq = Sequencer(), Sequencer()
        self._frame_pub: Any = None
        self._next_jpeg = 0.0

    def run(self, stop: threading.Event) -> None:
        self._frame_pub = self.node.session.declare_publisher(self.keys.tool_camera_frame)
        connected, retry_at = False, 0.0
        last_frame = time.monotonic()
        times: collections.deque[float] = collections.deque(maxlen=30)
        timer = RateTimer(self.p.camera_rate_hz, stop)
        try:
            while timer.wait():
                now = time.monotonic()
                if not connected:
                    if now < retry_at:
                        continue
                    try:
                        self.camera.connect()
                        connected, last_frame = True, now
                    except CameraError as exc:
                        self.health.set_camera(f"camera: {exc}")
                        retry_at = now + RECONNECT_S
                        continue
                try:
                    frame = self.camera.read()
                except CameraError as exc:
                    self.health.set_camera(f"camera: {exc}")
                    self.camera.disconnect()
                    connected, retry_at = False, now + RECONNECT_S
                    continue
                if frame is None:
                    age = now - last_frame
                    if age > self.p.frame_timeout_s:
                        self.health.set_camera(f"camera: no frame for {age:.1f} s (timeout {self.p.frame_timeout_s} s)")
                    continue
                last_frame = now
                times.append(now)
                fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else 0.0
                self.health.camera_ok(fps)
                self._process(frame.image, frame.stamp_ns, frame.seq)
                if now >= self._next_jpeg:
                    self._next_jpeg = now + 1.0 / self.p.frame_publish_hz
                    self._publish_jpeg(frame.image, frame.stamp_ns, frame.seq)
        finally:
            self.camera.disconnect()
            self._frame_pub.undeclare()

    def _process(self, image: np.ndarray, stamp_ns: int, frame_seq: int) -> None:
        obs = self.detector.detect(image)
        tip = self.tips.nearest(stamp_ns, int(self.p.tip_max_skew_s * 1e9))
        if tip is None:
            latest = self.tips.latest_stamp()
            why = "none received" if latest is None else f"latest is {(stamp_ns - latest) * 1e-9:+.2f} s from the frame"
            self.health.set_kinematics(f"kinematics: no tip pose within {self.p.tip_max_skew_s} s of the frame "
                                       f"({why}); detections withheld")
            return
        self.health.set_kinematics(None)
        tip_stamp, T_tip = tip
        dets = [
            Detection(
                object_id=o.object_id, marker_id=o.marker_id,
                pose_base=_flat(to_base(T_tip, self.camera_on_tip, o.T_cam_marker)), pose_camera=_flat(o.T_cam_marker),
                reprojection_error_px=min(o.reprojection_error_px, 10_000.0),
                range_mm=float(np.linalg.norm(o.T_cam_marker[:3, 3])),
            )
            for o in obs
        ]
        self.node.publish(self.keys.tool_detections, Detections(
            stamp_ns=stamp_ns, seq=self._det_seq.next(), frame_stamp_ns=stamp_ns, frame_seq=frame_seq,
            tip_stamp_ns=tip_stamp, camera=self.p.camera_name, detections=dets,
        ))

    def _publish_jpeg(self, image: np.ndarray, stamp_ns: int, frame_seq: int) -> None:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.p.jpeg_quality])
        if not ok:
            log.warning("JPEG encoding failed for frame %d", frame_seq)
            return
        h, w = image.shape[:2]
        header = FrameHeader(stamp_ns=stamp_ns, seq=self._frame_seq.next(), frame_seq=frame_seq, width_px=w,
                             height_px=h, camera=self.p.camera_name)
        self._frame_pub.put(buf.tobytes(), attachment=encode(header))


class SensorLoop:
    """Suction commands and sensor readings on one thread, so the board sees one request at a time."""

    def __init__(self, p: VisionParams, node: Node, sensor: ToolSensor, health: Health) -> None:
        self.p, self.node, self.sensor, self.health = p, node, sensor, health
        self.keys = node.keys
        self.commands: queue.Queue[zenoh.Query] = queue.Queue(maxsize=64)
        self._su_seq, self._f_seq, self._rep_seq = Sequencer(), Sequencer(), Sequencer()
        self._connected = False

    def run(self, stop: threading.Event) -> None:
        retry_at = 0.0
        last_reading = time.monotonic()
        timer = RateTimer(self.p.sensor_rate_hz, stop)
        try:
            while timer.wait():
                now = time.monotonic()
                if not self._connected and now >= retry_at:
                    try:
                        self.sensor.connect()
                        self._connected, last_reading = True, now
                    except SensorError as exc:
                        self.health.set_sensor(f"sensor: {exc}")
                        retry_at = now + RECONNECT_S
                while not self.commands.empty():
                    self.node.serve(self.commands.get_nowait(), SuctionCommand, self._command)
                if not self._connected:
                    continue
                try:
                    r = self.sensor.read()
                except SensorError as exc:
                    self.health.set_sensor(f"sensor: {exc}")
                    self.sensor.disconnect()
                    self._connected, retry_at = False, now + RECONNECT_S
                    continue
                if r is None:
                    age = now - last_reading
                    if age > self.p.reading_timeout_s:
                        self.health.set_sensor(f"sensor: no reading for {age:.1f} s "
                                               f"(timeout {self.p.reading_timeout_s} s)")
                    continue
                last_reading = now
                self.health.sensor_ok()
                self.node.publish(self.keys.tool_suction_state, SuctionState(
                    stamp_ns=r.stamp_ns, seq=self._su_seq.next(),
                    pressure_kpa=float(np.clip(r.pressure_kpa, -200, 1000)),
                    sealed=r.pressure_kpa <= self.p.seal_threshold_kpa, pump_on=r.pump_on, vent_open=r.vent_open,
                ))
                self.node.publish(self.keys.tool_force, ForceReading(
                    stamp_ns=r.stamp_ns, seq=self._f_seq.next(), force_n=float(np.clip(r.force_n, -1000, 1000))))
        finally:
            while not self.commands.empty():
                q = self.commands.get_nowait()
                self.node.reply_error(q, None, "shutdown", "tool head stopping")
                q.drop()
            self.sensor.disconnect()

    def _command(self, req: SuctionCommand) -> SuctionReply:
        if not self._connected:
            raise RequestFailed("sensor_fault", f"suction board not connected ({self.health.sensor_fault()})")
        try:
            pump, vent = self.sensor.send(req.cmd)
        except SensorError as exc:
            self.health.set_sensor(f"sensor: {exc}")
            raise RequestFailed("sensor_fault", str(exc)) from exc
        log.info("suction %s: pump %s, vent %s", req.cmd.value, pump, vent)
        return SuctionReply(id=req.id, stamp_ns=self.node.clock.now_ns(), seq=self._rep_seq.next(), cmd=req.cmd,
                            pump_on=pump, vent_open=vent)


class VisionService:
    """Main thread: routes the inbox (tip poses, suction queries) and publishes the status."""

    def __init__(self, cfg: VisionConfig, node: Node, camera: Camera, sensor: ToolSensor,
                 detector: FiducialDetector, camera_on_tip: np.ndarray) -> None:
        self.p = cfg.vision
        self.node = node
        self.tips = TipBuffer()
        self.health = Health(self.p.camera_name, type(camera).__name__, type(sensor).__name__,
                             self.p.frame_timeout_s, self.p.reading_timeout_s)
        self.camera_loop = CameraLoop(self.p, node, camera, detector, camera_on_tip, self.tips, self.health)
        self.sensor_loop = SensorLoop(self.p, node, sensor, self.health)
        self._status_seq = Sequencer()
        self._bad = 0

    def declare(self) -> None:
        self.node.subscribe(self.node.keys.kinematics_state, "kin")
        self.node.queryable(self.node.keys.tool_suction_cmd, "suction")

    def run(self, stop: threading.Event) -> None:
        threads = [threading.Thread(target=self.camera_loop.run, args=(stop,), name="camera", daemon=True),
                   threading.Thread(target=self.sensor_loop.run, args=(stop,), name="sensor", daemon=True)]
        for t in threads:
            t.start()
        timer = RateTimer(100.0, stop)
        next_status, last_sent = 0.0, None
        try:
            while timer.wait():
                self._drain()
                now = time.monotonic()
                status = self.health.status(self.node.clock.now_ns(), 0)
                key = (status.state, status.fault)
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

    def _drain(self) -> None:
        while True:
            try:
                item = self.node.inbox.get_nowait()
            except queue.Empty:
                return
            if item.tag == "kin":
                try:
                    ks = decode(item.item.payload.to_bytes(), KinematicsState)
                except CodecError as exc:
                    self._bad += 1
                    log.error("kinematics state rejected (%d so far): %s", self._bad, exc)
                    continue
                self.tips.add(ks.stamp_ns, np.reshape(ks.tip_pose, (4, 4)))
            elif item.tag == "suction":
                try:
                    self.sensor_loop.commands.put_nowait(item.item)
                except queue.Full:
                    self.node.reply_error(item.item, None, "busy", "too many suction commands queued")
                    item.item.drop()


def main(cfg: VisionConfig, config_path: str = "configs/vision.toml") -> None:
    p = cfg.vision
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
