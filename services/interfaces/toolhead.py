"""Messages of the tool-head service (`tool/...`); the task runner imports these types to decode them."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

import msgspec

from services.common.messages import (
    ForceN,
    Message,
    Name,
    Pose,
    PressureKpa,
    Reply,
    Request,
    Seconds,
    Seq,
    ShortText,
    StampNs,
)

MarkerId = Annotated[int, msgspec.Meta(ge=0, le=999)]
Px = Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)]
RangeMm = Annotated[float, msgspec.Meta(ge=0.0, le=100_000.0)]
Fps = Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)]
Pixels = Annotated[int, msgspec.Meta(ge=1, le=16_384)]


class Detection(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One fiducial: marker frame z out of the face, x right and y up in the marker image; mm."""

    object_id: Name  # the object the marker is on (configs/vision.toml [[vision.markers]])
    marker_id: MarkerId
    pose_base: Pose  # in the robot base frame, via the tip pose of `Detections.tip_stamp_ns`
    pose_camera: Pose  # in the camera frame (OpenCV: x right, y down, z along the optical axis)
    reprojection_error_px: Px  # RMS over the four corners
    range_mm: RangeMm  # camera to marker centre


class Detections(Message, kw_only=True):
    """`<prefix>/tool/detections`, one per processed frame (an empty list: nothing seen in it).

    `stamp_ns` = `frame_stamp_ns` (when the image was taken). Not published when no kinematics
    state lies within `tip_max_skew_s` of the frame: a base-frame pose would then be a guess.
    """

    frame_stamp_ns: StampNs
    frame_seq: Seq
    tip_stamp_ns: StampNs  # stamp of the kinematics state whose tip pose was used
    camera: Name
    detections: Annotated[list[Detection], msgspec.Meta(max_length=64)]


MmPerS = Annotated[float, msgspec.Meta(ge=-10_000.0, le=10_000.0)]
StdMm = Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)]


class TrackState(StrEnum):
    TRACKING = "tracking"  # updated from this frame's detection
    COASTING = "coasting"  # no accepted detection in the latest frame(s): predicted from the last one
    LOST = "lost"  # none for [vision.tracking] lost_after_s: the last filtered pose, not to be acted on


class Track(Message, kw_only=True):
    """`<prefix>/tool/track`: one object's filtered pose, one message per tracked object per processed frame.

    `stamp_ns` is the publish time: `pose_base` and `velocity_mm_s` are predicted from the last accepted
    exposure (`measured_stamp_ns`) to it, so the camera-to-publish latency is accounted for (at most
    [vision.tracking] max_predict_s of extrapolation). `seq` counts the messages on the key (all objects).
    """

    object_id: Name
    frame_stamp_ns: StampNs  # exposure of the frame this message follows
    measured_stamp_ns: StampNs  # exposure of the last detection the filter accepted
    state: TrackState
    pose_base: Pose  # row-major 4x4 in the robot base frame, mm
    velocity_mm_s: Annotated[list[MmPerS], msgspec.Meta(min_length=3, max_length=3)]
    position_std_mm: StdMm  # one axis' standard deviation of the predicted position
    age_s: Seconds  # stamp_ns - measured_stamp_ns
    tracked_s: Seconds  # how long this track has been measured (a restart or re-acquisition starts at 0)


class FrameHeader(Message, kw_only=True):
    """Zenoh attachment of each JPEG sample on `<prefix>/tool/camera/frame` (the payload is the JPEG)."""

    frame_seq: Seq  # the camera's own frame counter (frames between published ones are skipped)
    width_px: Pixels
    height_px: Pixels
    encoding: Name = "jpeg"
    camera: Name


class SuctionCmd(StrEnum):
    ON = "on"  # vent closed, pump on
    VENT = "vent"  # pump off, vent open: the cup returns to ambient and lets go
    OFF = "off"  # pump off, vent closed: a sealed cup holds until it leaks


class SuctionCommand(Request, kw_only=True):
    """Query body on `<prefix>/tool/suction/cmd`.

    `on` and `vent` change what the cup holds, so they need the commanding client's live liveliness token
    `<prefix>/alive/<client>` (else `no_client`); `off` does not. While an e-stop is latched, `on`, `vent`
    and `off` are refused with `estop` until the operator's clear on `<prefix>/safety/clear` (not a command
    of this API: services/interfaces/safety.ClearLatch).
    """

    cmd: SuctionCmd
    client: Name  # the commanding client (the task runner: "task")


class SuctionReply(Reply, kw_only=True):
    """The measured state once the command was applied (valves as the device confirms them)."""

    cmd: SuctionCmd
    pump_on: bool
    vent_open: bool
    estop: bool  # the e-stop latch after the command
    # The newest pressure measurement (None before the first one); the serial board samples it in the
    # same exchange that set the valves, the simulator up to one sensor cycle earlier.
    pressure_kpa: PressureKpa | None = None
    sealed: bool | None = None
    measured_stamp_ns: StampNs | None = None


class SuctionState(Message, kw_only=True):
    """`<prefix>/tool/suction/state`; `stamp_ns` is when the pressure was measured. Gauge pressure."""

    pressure_kpa: PressureKpa  # 0 ambient, negative vacuum
    sealed: bool  # pressure at or below the configured seal threshold
    pump_on: bool
    vent_open: bool
    estop: bool = False  # an e-stop is latched: the cup keeps holding, commands refused until safety/clear


class ForceReading(Message, kw_only=True):
    """`<prefix>/tool/force`; `stamp_ns` is when the force was measured."""

    force_n: ForceN  # along the tool axis, positive when the tool is pushed back (compression)


class Health(StrEnum):
    OK = "ok"
    FAULT = "fault"


class ToolStatus(Message, kw_only=True):
    """`<prefix>/tool/status`, at 2 Hz and on every change. `fault` names every current problem."""

    state: Health
    fault: ShortText | None = None
    camera: Name
    camera_ok: bool
    sensor: Name
    sensor_ok: bool
    kinematics_ok: bool  # a recent enough tip pose for base-frame detections
    frame_age_s: Seconds | None = None
    reading_age_s: Seconds | None = None
    camera_fps: Fps = 0.0
    # The suction's place in the safety chain (docs/toolhead.md). An e-stop latch is a fault (named in
    # `fault`); a silent commanding client is only reported: the cup holds, it never lets go on its own.
    estop: bool = False
    client: Name | None = None  # the commanding client: the last one whose `on` / `vent` was applied
    deadman: ShortText | None = None  # why that client counts as silent (None: it is alive and beating)
