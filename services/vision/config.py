"""Configuration of the tool-head service (`configs/vision.toml`)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from services.common.bus import BusConfig
from services.common.config import load_toml

Pos = Annotated[float, msgspec.Meta(gt=0.0, le=100_000.0)]
Seconds = Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)]
Rate = Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]


class Intrinsics(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Pinhole camera (OpenCV convention, pixel centres at integers) with Brown-Conrady distortion."""

    width_px: Annotated[int, msgspec.Meta(ge=16, le=8192)] = 640
    height_px: Annotated[int, msgspec.Meta(ge=16, le=8192)] = 480
    fx_px: Pos = 600.0
    fy_px: Pos = 600.0
    cx_px: Annotated[float, msgspec.Meta(ge=0.0, le=8192.0)] = 319.5
    cy_px: Annotated[float, msgspec.Meta(ge=0.0, le=8192.0)] = 239.5
    dist: Annotated[list[Annotated[float, msgspec.Meta(ge=-10.0, le=10.0)]],
                    msgspec.Meta(min_length=5, max_length=5)] = msgspec.field(default_factory=lambda: [0.0] * 5)


class RenderParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Image formation of the simulated camera."""

    noise_sigma: Annotated[float, msgspec.Meta(ge=0.0, le=50.0)] = 2.0  # grey levels
    light_min: Annotated[float, msgspec.Meta(gt=0.0, le=2.0)] = 0.75  # illumination gain range
    light_max: Annotated[float, msgspec.Meta(gt=0.0, le=2.0)] = 1.15
    light_period_s: Seconds = 7.0
    gradient: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.25  # side-to-side light fall-off
    blur_sigma_px: Annotated[float, msgspec.Meta(ge=0.0, le=5.0)] = 0.6
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**31)] = 1


class SimCameraConfig(msgspec.Struct, tag="sim", tag_field="type", forbid_unknown_fields=True, kw_only=True):
    """Renders the tip camera from `sim/world` (the only vision code that may read it)."""

    render: RenderParams = msgspec.field(default_factory=RenderParams)
    # A still scene (camera and markers where they were) is rendered again only this often; 0: every frame.
    static_refresh_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 1.0


class OpenCvCameraConfig(msgspec.Struct, tag="opencv", tag_field="type", forbid_unknown_fields=True, kw_only=True):
    """Any `cv2.VideoCapture` source: a device index ("0") or a file / URL."""

    source: Annotated[str, msgspec.Meta(min_length=1, max_length=1024)]
    loop: bool = False  # files: start again at the end instead of reporting a fault
    fps: Rate | None = None  # files: playback rate (default: the file's own)


CameraConfig = SimCameraConfig | OpenCvCameraConfig


class MarkerConfig(msgspec.Struct, forbid_unknown_fields=True):
    id: Annotated[int, msgspec.Meta(ge=0, le=999)]
    object_id: Name
    size_mm: Annotated[float, msgspec.Meta(gt=1.0, le=500.0)]


class DetectorConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    dictionary: Literal["DICT_4X4_50", "DICT_5X5_50", "DICT_6X6_50", "DICT_APRILTAG_36h11"] = "DICT_4X4_50"
    refine: Literal["none", "subpix", "contour", "apriltag"] = "subpix"
    # Tracking (tracker.py): frames are searched only around the markers of the last frame, and in full
    # every this many frames, when nothing is tracked, or when a tracked marker is lost. 1: every frame in full.
    full_frame_every: Annotated[int, msgspec.Meta(ge=1, le=300)] = 6


class TrackingParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Continuous tracking (tracking.py, docs/toolhead.md "Continuous tracking"): tool/track."""

    enabled: bool = False  # off: tool/track is never published (no extra detection while only it is wanted)
    position_std_mm: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 0.3  # a detection's position noise
    # White-acceleration spectral density of the constant-velocity model (mm^2/s^3): how fast the filter
    # trusts a new motion over its prediction (docs/toolhead.md: derived from the head motion's spectrum).
    accel_psd_mm2_s3: Annotated[float, msgspec.Meta(gt=0.0, le=1e7)] = 200.0
    initial_velocity_std_mm_s: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)] = 20.0
    orientation_tau_s: Seconds = 0.1  # first-order low-pass on the orientation
    lost_after_s: Seconds = 0.5  # no accepted detection for this long: lost
    max_predict_s: Seconds = 0.2  # the furthest a pose is extrapolated past its last detection
    gate_sigma: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 4.0  # position gate, std per axis
    gate_min_mm: Annotated[float, msgspec.Meta(ge=0.0, le=1000.0)] = 4.0  # a residual under this always passes
    gate_rotation_deg: Annotated[float, msgspec.Meta(gt=0.0, le=180.0)] = 20.0
    reacquire_frames: Annotated[int, msgspec.Meta(ge=1, le=100)] = 3  # consistent rejections: restart there


class SimSensorConfig(msgspec.Struct, tag="sim", tag_field="type", forbid_unknown_fields=True, kw_only=True):
    """Drives the simulator's pneumatics (`sim/tool/cmd`) and reads pressure and force from `sim/world`."""

    noise_kpa: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.1
    noise_n: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.01
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**31)] = 2
    reply_timeout_s: Seconds = 1.0


class SerialSensorConfig(msgspec.Struct, tag="serial", tag_field="type", forbid_unknown_fields=True, kw_only=True):
    """The tool-head board on the motor line protocol (docs/motor-protocol.md, "Tool-head commands")."""

    port: Annotated[str, msgspec.Meta(min_length=1, max_length=256)]
    baud: Annotated[int, msgspec.Meta(ge=1200, le=12_000_000)] = 115_200
    reply_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=5.0)] = 0.05
    max_failures: Annotated[int, msgspec.Meta(ge=1, le=100)] = 3
    reconnect_interval_s: Seconds = 0.5


SensorConfig = SimSensorConfig | SerialSensorConfig


class VisionParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    robot: str = "configs/robot.toml"  # the camera pose on the tip
    clock: Literal["wall", "sim"] = "wall"
    camera_name: Name = "tip"
    camera: CameraConfig = msgspec.field(default_factory=SimCameraConfig)
    intrinsics: Intrinsics = msgspec.field(default_factory=Intrinsics)
    detector: DetectorConfig = msgspec.field(default_factory=DetectorConfig)
    tracking: TrackingParams = msgspec.field(default_factory=TrackingParams)
    markers: Annotated[list[MarkerConfig], msgspec.Meta(min_length=1, max_length=64)]
    camera_rate_hz: Rate = 30.0  # camera loop: frames are taken and processed at up to this rate
    frame_publish_hz: Rate = 5.0  # JPEG frames on tool/camera/frame
    # tool/detections/view (the viewers' copy, never a control input): at most this often; with only it
    # subscribed, frames are taken and detected only this often too (the camera rate is for tool/detections).
    view_hz: Rate = 5.0
    jpeg_quality: Annotated[int, msgspec.Meta(ge=10, le=100)] = 80
    frame_timeout_s: Seconds = 1.0  # no frame for this long: camera fault
    tip_max_skew_s: Seconds = 0.25  # kinematics state must be this close to the frame's stamp
    # A kinematics state stamped further than this from the local (wall) clock is rejected: a wrong
    # clock or a corrupt stamp must not pair a frame with a tip pose of another moment.
    stamp_window_s: Seconds = 1.0
    sensor: SensorConfig = msgspec.field(default_factory=SimSensorConfig)
    sensor_rate_hz: Rate = 50.0
    reading_timeout_s: Seconds = 0.5  # no fresh reading for this long: sensor fault
    seal_threshold_kpa: Annotated[float, msgspec.Meta(ge=-100.0, le=0.0)] = -30.0
    # The commanding client counts as silent after this long without a heartbeat. Reported in tool/status
    # only: the suction is a holding function, silence never changes the pump (docs/toolhead.md).
    deadman_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 0.1
    status_hz: Rate = 2.0


class VisionConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    vision: VisionParams


def load_config(path: str) -> VisionConfig:
    cfg = load_toml(path, VisionConfig)
    ids = [mk.id for mk in cfg.vision.markers]
    if len(set(ids)) != len(ids):
        raise ValueError(f"config {path}: vision.markers ids must be unique, got {ids}")
    return cfg
