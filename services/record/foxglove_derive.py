"""Derived Foxglove channels: the camera as foxglove.CompressedImage, the robot's frames as FrameTransforms.

The raw channels stay the record of truth (replay and lockstep read only those); these are a view for
Foxglove, computed by the recorder's writer thread from the raw samples as they are written. Their topics
start with `/`, which no Zenoh key can, so they can never be mistaken for (or replayed onto) a bus key.

Frames (Foxglove's units, m): `world` (configs/station.toml: z up) -> `base` (the stage's station pose
plus `base/state` offset) -> `tip` and `tool` (`kinematics/state` poses) ; `tip` -> `camera` (the mount
of configs/robot.toml [tool], optical axis +z: the frame of the `/camera` images).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from services.interfaces.kinematics import KinematicsState
from services.interfaces.platform import BaseState
from services.interfaces.toolhead import Detections, FrameHeader
from services.station.station import Station

from . import foxglove_msgs as fx
from .foxglove_camera import CameraModel, load_camera
from .foxglove_scene import backbone_scene, station_scene
from .schemas import suffix_of

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_STATION = ROOT / "configs/station.toml"
DEFAULT_ROBOT = ROOT / "configs/robot.toml"
DEFAULT_VISION = ROOT / "configs/vision.toml"

TOPIC_CAMERA = "/camera"
TOPIC_CALIBRATION = "/camera/calibration"  # once, with the first image (Foxglove's 3D panel projects it)
TOPIC_ANNOTATIONS = "/camera/annotations"  # the detected markers, stamped as their frame
TOPIC_TF = "/tf"
TOPIC_SCENE_STATION = "/scene/station"  # once: Foxglove's seek backfill gives each topic's last message
TOPIC_SCENE_ROBOT = "/scene/robot"
WORLD, BASE, TIP, TOOL, CAMERA = "world", "base", "tip", "tool", "camera"
ROBOT_SCENE_HZ = 10.0  # the backbone line is ~100 points: at the kinematics' 100 Hz it would dwarf the rest

_kin = msgspec.json.Decoder(KinematicsState)
_base = msgspec.json.Decoder(BaseState)
_header = msgspec.json.Decoder(FrameHeader)
_dets = msgspec.json.Decoder(Detections)
_enc = msgspec.json.Encoder()


@dataclass(frozen=True)
class Derived:
    """One message of a derived channel."""

    topic: str
    schema_name: str
    data: bytes
    publish_ns: int
    source: str  # the raw key it was derived from


def frame_transform(parent: str, child: str, T_mm: Sequence[float] | np.ndarray, stamp_ns: int) -> fx.FrameTransform:
    """A FrameTransform from a 4x4 pose in mm (row-major flat 16, or a matrix)."""
    T = np.asarray(T_mm, dtype=np.float64).reshape(4, 4)
    x, y, z, w = fx.quaternion(T)
    return fx.FrameTransform(
        timestamp=fx.Time.of_ns(stamp_ns), parent_frame_id=parent, child_frame_id=child,
        translation=fx.Vector3(x=float(T[0, 3]) / 1000, y=float(T[1, 3]) / 1000, z=float(T[2, 3]) / 1000),
        rotation=fx.Quaternion(x=x, y=y, z=z, w=w))


class FoxgloveDeriver:
    """Turns raw samples into derived Foxglove messages; `derive()` runs on the recorder's writer thread.

    `station` (world poses of the stations, for world -> base), `camera_in_tip` (4x4, mm) and `camera`
    (intrinsics, marker sizes) are optional: without them the `/tf` tree starts at `base`, has no camera
    frame, or the images have no calibration and no detection overlay.
    """

    def __init__(self, prefix: str = "swab", station: Station | None = None, camera_in_tip: np.ndarray | None = None,
                 scene: bool = True, camera: CameraModel | None = None) -> None:
        self.prefix = prefix
        self.station = station
        self.camera_in_tip = camera_in_tip
        self.camera = camera
        self.scene = scene
        self._calibrated = False
        self.derived = 0
        self.skipped = 0  # raw samples that did not decode (the reader flags those as invalid)
        self._scene_sent = False
        self._last_robot_scene_ns = -(10**18)
        self._unknown_stations: set[str] = set()
        self._handlers: dict[str, Callable[[bytes, bytes | None, int], list[Derived]]] = {
            "tool/camera/frame": self._camera, "kinematics/state": self._kinematics, "base/state": self._base_state,
            "tool/detections": self._detections}

    @classmethod
    def from_configs(cls, prefix: str = "swab", station_path: str | Path | None = DEFAULT_STATION,
                     robot_path: str | Path | None = DEFAULT_ROBOT, vision_path: str | Path | None = DEFAULT_VISION,
                     scene: bool = True) -> FoxgloveDeriver:
        """From the station and robot descriptions; a missing or invalid one leaves its frames out (logged)."""
        station, camera = None, None
        if station_path is not None:
            try:
                from services.station.station import load_station

                station = load_station(station_path)
            except (OSError, ValueError) as exc:
                log.warning("foxglove: no world frame (%s)", exc)
        if robot_path is not None:
            try:
                from services.robot_model.robot import load_model

                camera = np.asarray(load_model(robot_path).camera)
            except (OSError, ValueError) as exc:
                log.warning("foxglove: no camera frame (%s)", exc)
        return cls(prefix, station, camera, scene, load_camera(vision_path) if vision_path is not None else None)

    def derive(self, topic: str, payload: bytes, attachment: bytes | None, recv_ns: int) -> list[Derived]:
        handler = self._handlers.get(suffix_of(topic, self.prefix))
        if handler is None:
            return []
        try:
            out = handler(payload, attachment, recv_ns)
        except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as exc:
            self.skipped += 1
            log.debug("foxglove: %s not derived: %s", topic, exc)
            return []
        except Exception:  # a bug in this view must never stop the recording of the raw samples
            self.skipped += 1
            if self.skipped == 1 or self.skipped % 1000 == 0:
                log.exception("foxglove: %s not derived (%d so far)", topic, self.skipped)
            return []
        if self.scene and not self._scene_sent and self.station is not None:
            self._scene_sent = True
            t = out[0].publish_ns if out else recv_ns
            out.append(self._msg(TOPIC_SCENE_STATION, station_scene(self.station, t), t, topic))
        self.derived += len(out)
        return out

    def _msg(self, topic: str, msg: msgspec.Struct, stamp_ns: int, source: str) -> Derived:
        return Derived(topic, f"foxglove.{type(msg).__name__}", _enc.encode(msg), stamp_ns, source)

    # --- one handler per raw key ----------------------------------------------------------------------
    def _camera(self, payload: bytes, attachment: bytes | None, recv_ns: int) -> list[Derived]:
        if payload[:3] != b"\xff\xd8\xff":
            raise ValueError("not a JPEG image")
        stamp = recv_ns
        if attachment:
            stamp = _header.decode(attachment).stamp_ns  # when the image was taken
        img = fx.CompressedImage(timestamp=fx.Time.of_ns(stamp), frame_id=CAMERA, data=payload, format="jpeg")
        out = [self._msg(TOPIC_CAMERA, img, stamp, "tool/camera/frame")]
        if self.camera is not None and not self._calibrated:
            self._calibrated = True
            out.append(self._msg(TOPIC_CALIBRATION, self.camera.calibration(stamp, CAMERA), stamp, "tool/camera/frame"))
        return out

    def _detections(self, payload: bytes, attachment: bytes | None, recv_ns: int) -> list[Derived]:
        if self.camera is None:
            return []
        dets = _dets.decode(payload)
        return [self._msg(TOPIC_ANNOTATIONS, self.camera.annotations(dets), dets.frame_stamp_ns, "tool/detections")]

    def _kinematics(self, payload: bytes, attachment: bytes | None, recv_ns: int) -> list[Derived]:
        st = _kin.decode(payload)
        tfs = [frame_transform(BASE, TIP, st.tip_pose, st.stamp_ns),
               frame_transform(BASE, TOOL, st.tool_pose, st.stamp_ns)]
        if self.camera_in_tip is not None:
            tfs.append(frame_transform(TIP, CAMERA, self.camera_in_tip, st.stamp_ns))
        out = [self._msg(TOPIC_TF, fx.FrameTransforms(transforms=tfs), st.stamp_ns, "kinematics/state")]
        if self.scene and st.stamp_ns - self._last_robot_scene_ns >= 1e9 / ROBOT_SCENE_HZ:
            self._last_robot_scene_ns = st.stamp_ns
            out.append(self._msg(TOPIC_SCENE_ROBOT, backbone_scene(st.backbone_mm, st.section_end_index, st.stamp_ns),
                                 st.stamp_ns, "kinematics/state"))
        return out

    def _base_state(self, payload: bytes, attachment: bytes | None, recv_ns: int) -> list[Derived]:
        st = _base.decode(payload)
        if self.station is None:
            return []
        try:
            nominal = self.station.station_base(st.station)
        except KeyError:
            if st.station not in self._unknown_stations:
                self._unknown_stations.add(st.station)
                log.warning("foxglove: station %r is not in the station description: no world -> base", st.station)
            return []
        # The offset is along the robot base axes, from the station's nominal base pose.
        T = np.asarray(nominal, dtype=np.float64).copy()
        T[:3, 3] += T[:3, :3] @ np.asarray(st.offset_mm, dtype=np.float64)
        tf = fx.FrameTransforms(transforms=[frame_transform(WORLD, BASE, T, st.stamp_ns)])
        return [self._msg(TOPIC_TF, tf, st.stamp_ns, "base/state")]


__all__ = ["CAMERA", "TOPIC_CAMERA", "TOPIC_TF", "Derived", "FoxgloveDeriver", "frame_transform"]
