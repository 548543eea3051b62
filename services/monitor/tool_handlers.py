"""Handlers of the tool head's, the base stage's and the simulator's keys (typed by the topic registry)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import rerun as rr

from services.interfaces import platform as plat
from services.interfaces import sim
from services.interfaces import toolhead as th

from .camera import DETECTIONS, IMAGE, marker_outlines
from .decode import pose4

if TYPE_CHECKING:
    from .handlers import MonitorLogger

MARKER_GREEN = [[40, 200, 90]]


def _transform(flat: list[float]) -> rr.Transform3D:
    T = pose4(flat)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def camera_frame(lg: MonitorLogger, jpeg: bytes, stamp_ns: int) -> None:
    """A raw JPEG; `stamp_ns` is its FrameHeader's stamp (from the attachment) or the receive time."""
    if jpeg[:3] != b"\xff\xd8\xff":
        raise ValueError("camera frame is not a JPEG")
    lg.time(stamp_ns)
    lg.log(IMAGE, rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))


def detections(lg: MonitorLogger, msg: th.Detections, stamp_ns: int) -> None:
    lg.time(msg.stamp_ns)
    pos, labels, axes = [], [], []
    for d in msg.detections:
        T = pose4(d.pose_base)
        pos.append(T[:3, 3])
        axes.append(T[:3, 2] * 15.0)
        labels.append(d.object_id)
    # In 3D the objects carry the names; on the image each outline is labelled with what it is.
    lg.log("world/robot/fiducials", rr.Points3D(pos, radii=2.5, colors=MARKER_GREEN, labels=labels,
                                                show_labels=False))
    lg.log("world/robot/fiducials/normals", rr.Arrows3D(origins=pos, vectors=axes, colors=MARKER_GREEN))
    k = lg.view.intrinsics
    if k is not None:
        outlines = marker_outlines(k, [pose4(d.pose_camera) for d in msg.detections],
                                   [d.marker_id for d in msg.detections])
        lg.log(DETECTIONS, rr.LineStrips2D(outlines, colors=MARKER_GREEN, radii=2.0,
                                           labels=[f"{d.object_id} #{d.marker_id}" for d in msg.detections]))


def suction_state(lg: MonitorLogger, msg: th.SuctionState, stamp_ns: int) -> None:
    lg.time(msg.stamp_ns)
    lg.scalar("plots/suction/pressure_kpa", msg.pressure_kpa)
    lg.scalar("plots/suction/sealed", msg.sealed)
    lg._sealed = msg.sealed
    lg.update_swab()


def tool_force(lg: MonitorLogger, msg: th.ForceReading, stamp_ns: int) -> None:
    lg.time(msg.stamp_ns)
    lg.scalar("plots/force/tip_n", msg.force_n)


def tool_status(lg: MonitorLogger, msg: th.ToolStatus, stamp_ns: int) -> None:
    lg.time(msg.stamp_ns)
    health = str(msg.state)
    if health != lg._tool_health:
        lg.log("tool/status", rr.StateChange(state=health))
        lg.log("tool/events", rr.TextLog(f"tool head {health}" + (f": {msg.fault}" if msg.fault else ""),
                                         level="WARN" if msg.fault else "INFO"))
        lg._tool_health = health
    lg.scalar("plots/tool/camera_fps", msg.camera_fps)


def base_state(lg: MonitorLogger, msg: plat.BaseState, stamp_ns: int) -> None:
    lg.time(msg.stamp_ns)
    lg.plot("plots/base/offset_mm", [float(v) for v in msg.offset_mm])
    status = str(msg.status)
    if status != lg._base_status:
        lg.log("base/status", rr.StateChange(state=status))
        lg._base_status = status


def sim_world(lg: MonitorLogger, msg: sim.WorldState, stamp_ns: int) -> None:
    """Ground truth from the simulator: the robot base and true tip in the world, the swabs, the markers."""
    lg.time(msg.stamp_ns)
    lg.log("world/robot", _transform(msg.base.pose_world))
    lg.log("world/sim/tip", _transform(msg.robot.tip_pose_world))
    lg.scalar("plots/sim/model_tip_error_mm", msg.robot.model_tip_error_mm)
    strips, labels = [], []
    for sw in msg.swabs:
        T = pose4(sw.pose_world)
        strips.append([T[:3, 3], T[:3, 3] + sw.length_mm * T[:3, 2]])
        labels.append(f"{sw.id} ({sw.status})")
        if sw.head is not None:
            H = pose4(sw.head.pose_world)
            strips.append([H[:3, 3], H[:3, 3] + sw.head.length_mm * H[:3, 2]])
            labels.append(f"{sw.id} head")
    # Swabs and markers stand still most of the time: logged only when they move or change (0.1 mm).
    if strips and _changed(lg, "swabs", (np.round(strips, 1).tobytes(), tuple(labels))):
        lg.log("world/sim/swabs", rr.LineStrips3D(strips, radii=1.2, labels=labels, colors=[[250, 250, 210]],
                                                  show_labels=False))
    if msg.markers:
        pts = [pose4(m.pose_world)[:3, 3] for m in msg.markers]
        if _changed(lg, "markers", (np.round(pts, 1).tobytes(), tuple(m.id for m in msg.markers))):
            lg.log("world/sim/markers", rr.Points3D(pts, radii=2.0, labels=[str(m.id) for m in msg.markers],
                                                    colors=[[20, 20, 20]], show_labels=False))
    for text in new_events(lg._sim_events, msg.events):
        lg.log("sim/events", rr.TextLog(text, level="INFO"))
    lg._sim_events = list(msg.events)


def _changed(lg: MonitorLogger, what: str, value: object) -> bool:
    if lg._sim_static.get(what) == value:
        return False
    lg._sim_static[what] = value
    return True


def new_events(before: list[str], now: list[str]) -> list[str]:
    """The events of `now` not in `before`: the simulator's list only appends and drops its oldest.

    The new list starts with the longest tail of the old one it still holds; what follows is new. Events
    carry no sequence number, so this is exact unless a whole list of identical lines turned over between
    two logged samples.
    """
    for k in range(min(len(before), len(now)), 0, -1):
        if before[len(before) - k:] == now[:k]:
            return now[k:]
    return list(now)
