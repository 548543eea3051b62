"""Handlers of the tool head's and the simulator's keys (camera, fiducials, suction, force, status, truth)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import rerun as rr

from .decode import as_bytes, decode_any, field, is_pose, pose4

if TYPE_CHECKING:
    from .handlers import MonitorLogger

VISION = "services.vision.messages"
SIM = "services.sim.messages"
JPEG_MAGIC = b"\xff\xd8\xff"


def _transform(flat: list[float]) -> rr.Transform3D:
    T = pose4(flat)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def camera_frame(lg: MonitorLogger, payload: bytes, stamp_ns: int) -> None:
    jpeg: bytes | None
    if payload[:3] == JPEG_MAGIC:
        jpeg, stamp = payload, stamp_ns  # raw JPEG: the caller's stamp (the frame header's, or receive time)
    else:
        msg = decode_any(payload, VISION, ("CameraFrame", "JpegFrame"))
        jpeg = as_bytes(field(msg, "jpeg", "data", "image", "jpeg_bytes"))
        stamp = field(msg, "stamp_ns", default=stamp_ns)
        if not jpeg:
            raise ValueError("camera frame without JPEG bytes")
    lg.time(stamp)
    lg.log("camera/image", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))


def detections(lg: MonitorLogger, payload: bytes, stamp_ns: int) -> None:
    msg = decode_any(payload, VISION, ("Detections",))
    lg.time(field(msg, "stamp_ns", default=stamp_ns))
    items = field(msg, "detections", "markers", "items", default=[]) or []
    pos, labels, axes = [], [], []
    for d in items:
        pose = field(d, "pose_base", "base_pose", "pose", "pose_mm", "T_base_marker")
        if not is_pose(pose):
            continue
        T = pose4(pose)
        pos.append(T[:3, 3])
        axes.append(T[:3, 2] * 15.0)
        labels.append(str(field(d, "object_id", "object", "name", "marker_id", "id", default="?")))
    lg.log("world/robot/fiducials", rr.Points3D(pos, radii=2.5, colors=[[40, 200, 90]], labels=labels))
    lg.log("world/robot/fiducials/normals", rr.Arrows3D(origins=pos, vectors=axes, colors=[[40, 200, 90]]))


def suction_state(lg: MonitorLogger, payload: bytes, stamp_ns: int) -> None:
    msg = decode_any(payload, VISION, ("SuctionState",))
    lg.time(field(msg, "stamp_ns", default=stamp_ns))
    lg.scalar("plots/suction/pressure_kpa", field(msg, "pressure_kpa"))
    lg.scalar("plots/suction/sealed", field(msg, "sealed"))


def tool_force(lg: MonitorLogger, payload: bytes, stamp_ns: int) -> None:
    msg = decode_any(payload, VISION, ("ForceReading",))
    lg.time(field(msg, "stamp_ns", default=stamp_ns))
    lg.scalar("plots/force/tip_n", field(msg, "force_n", "axial_n"))


def sim_world(lg: MonitorLogger, payload: bytes, stamp_ns: int) -> None:
    """Ground truth from the simulator: the robot base and true tip in the world, the swabs, the markers."""
    msg = decode_any(payload, SIM, ("WorldState",))
    lg.time(field(msg, "stamp_ns", default=stamp_ns))
    base, robot = field(field(msg, "base"), "pose_world"), field(msg, "robot")
    if is_pose(base):
        lg.log("world/robot", _transform(base))
    tip = field(robot, "tip_pose_world")
    if is_pose(tip):
        lg.log("world/sim/tip", _transform(tip))
        lg.scalar("plots/sim/model_tip_error_mm", field(robot, "model_tip_error_mm"))
    strips, labels = [], []
    for sw in field(msg, "swabs", default=[]) or []:
        pose, length = field(sw, "pose_world"), field(sw, "length_mm", default=0.0)
        if is_pose(pose):
            T = pose4(pose)
            strips.append([T[:3, 3], T[:3, 3] + float(length) * T[:3, 2]])
            labels.append(f"{field(sw, 'id')} ({field(sw, 'status')})")
        head = field(sw, "head")
        if head is not None and is_pose(field(head, "pose_world")):
            H = pose4(field(head, "pose_world"))
            strips.append([H[:3, 3], H[:3, 3] + float(field(head, "length_mm", default=0.0)) * H[:3, 2]])
            labels.append(f"{field(sw, 'id')} head")
    if strips:
        lg.log("world/sim/swabs", rr.LineStrips3D(strips, radii=1.2, labels=labels, colors=[[250, 250, 210]]))
    markers = [m for m in field(msg, "markers", default=[]) or [] if is_pose(field(m, "pose_world"))]
    if markers:
        lg.log("world/sim/markers", rr.Points3D([pose4(field(m, "pose_world"))[:3, 3] for m in markers], radii=2.0,
                                                labels=[str(field(m, "id")) for m in markers], colors=[[20, 20, 20]]))
    for text in field(msg, "events", default=[]) or []:
        lg.log("sim/events", rr.TextLog(str(text), level="INFO"))


def tool_status(lg: MonitorLogger, payload: bytes, stamp_ns: int) -> None:
    msg = decode_any(payload, VISION, ("ToolStatus",))
    lg.time(field(msg, "stamp_ns", default=stamp_ns))
    health = str(field(msg, "state", default="?"))
    if health != lg._tool_health:
        lg.log("tool/status", rr.StateChange(state=health))
        fault = field(msg, "fault")
        lg.log("tool/events", rr.TextLog(f"tool head {health}" + (f": {fault}" if fault else ""),
                                         level="WARN" if fault else "INFO"))
        lg._tool_health = health
    lg.scalar("plots/tool/camera_fps", field(msg, "camera_fps"))
