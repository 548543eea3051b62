"""The monitor's layout: the blueprint (built in code) and the static scene (axes, station objects)."""

from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .decode import is_pose, is_vec3

log = logging.getLogger(__name__)

AXIS_MM = 20.0
MAX_STATION_OBJECTS = 200
_CENTER_KEYS = ("position_mm", "center_mm", "centre_mm", "xyz_mm", "origin_mm", "pos_mm")
_SIZE_KEYS = ("size_mm", "dims_mm", "dimensions_mm", "extent_mm")
_RPY_KEYS = ("rpy_deg", "orientation_rpy_deg", "rotation_rpy_deg")
_BASE_NAMES = ("robot_base", "base", "robot")


def blueprint() -> rrb.Blueprint:
    """3D scene and tip camera on the left; cables, following error, tool head and the task on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="Robot and station"),
                rrb.Spatial2DView(origin="camera", name="Tip camera"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/cable_mm", name="Cable lengths [mm]"),
                rrb.TimeSeriesView(origin="plots/following_error_mm", name="Following error [mm]"),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin="plots/suction", name="Suction [kPa]"),
                    rrb.TimeSeriesView(origin="plots/force", name="Tip force [N]"),
                    rrb.TimeSeriesView(origin="plots/alpha_deg", name="Bending angles [deg]"),
                ),
                rrb.StateTimelineView(origin="/", contents=["task/state", "motors/status"], name="Task state"),
                rrb.TextLogView(origin="/", contents=["task/events", "motors/events", "monitor/log"],
                                name="Events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _rpy_matrix(rpy_deg: list[float]) -> np.ndarray:
    r, p, y = (math.radians(v) for v in rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _placement(table: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """(translation, rotation) of a station table: a 4x4 `pose` or a position (+ roll/pitch/yaw)."""
    pose = table.get("pose") or table.get("pose_mm")
    if is_pose(pose):
        T = np.asarray(pose, dtype=float).reshape(4, 4)
        return T[:3, 3], T[:3, :3]
    for k in _CENTER_KEYS:
        if is_vec3(table.get(k)):
            rpy = next((table[r] for r in _RPY_KEYS if is_vec3(table.get(r))), [0.0, 0.0, 0.0])
            return np.asarray(table[k], dtype=float), _rpy_matrix(rpy)
    return None


def station_objects(data: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Every table of a station file that places something, with a path-like name (`holder/swabs/0`)."""
    out: list[tuple[str, dict[str, Any]]] = []

    def walk(obj: Any, path: str) -> None:
        if len(out) >= MAX_STATION_OBJECTS:
            return
        if isinstance(obj, list):
            for i, item in enumerate(obj):
                name = item.get("name") if isinstance(item, dict) else None
                walk(item, f"{path}/{name if isinstance(name, str) else i}")
        elif isinstance(obj, dict):
            if path and _placement(obj) is not None:
                out.append((path.strip("/"), obj))
            for k, v in obj.items():
                if isinstance(v, dict | list):
                    walk(v, f"{path}/{k}")

    walk(data, "")
    return out


def log_station(rec: rr.RecordingStream, path: str | Path) -> int:
    """Log the station objects as static boxes/points under `world/station`; a missing file logs nothing."""
    p = Path(path)
    if not p.is_file():
        log.info("monitor: no station file %s: the scene shows the robot only", p)
        return 0
    try:
        data = tomllib.loads(p.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        log.warning("monitor: station file %s not shown: %s", p, exc)
        return 0
    n = 0
    for name, table in station_objects(data):
        placed = _placement(table)
        assert placed is not None
        t, R = placed
        leaf = name.rsplit("/", 1)[-1]
        if leaf in _BASE_NAMES and "/" not in name:
            # The robot base pose in the station frame: every robot entity hangs below it.
            rec.log("world/robot", rr.Transform3D(translation=t, mat3x3=R), static=True)
            continue
        size = next((table[k] for k in _SIZE_KEYS if is_vec3(table.get(k))), None)
        entity = f"world/station/{name}"
        if size is not None:
            rec.log(entity, rr.Boxes3D(centers=[t], half_sizes=[[s / 2 for s in size]], labels=[leaf],
                                       quaternions=[_quat(R)], colors=[[150, 150, 170]]), static=True)
        else:
            radius = float(table.get("radius_mm", 3.0)) if isinstance(table.get("radius_mm"), int | float) else 3.0
            rec.log(entity, rr.Points3D([t], radii=radius, labels=[leaf], colors=[[150, 150, 170]]), static=True)
        n += 1
    log.info("monitor: %d station objects from %s", n, p)
    return n


def _quat(R: np.ndarray) -> rr.Quaternion:
    """xyzw quaternion of a rotation matrix (Shepperd's method, numerically safe branch)."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return rr.Quaternion(xyzw=[x, y, z, w])


def static_scene(rec: rr.RecordingStream, station: str | Path | None) -> None:
    """What never changes: world axes (z up, mm), frame axes on tip and tool, the robot base, the station."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/robot/base", rr.Boxes3D(centers=[[0, 0, -5]], half_sizes=[[30, 30, 5]], colors=[[90, 90, 90]]),
            static=True)
    for frame in ("world/robot/tip", "world/robot/tool"):
        rec.log(frame, rr.TransformAxes3D(AXIS_MM), static=True)
    for i, name in enumerate(("c1", "c2", "c3", "c4", "c5", "c6", "c7", "c8")):
        color = [[60 + 25 * i, 200 - 20 * i, 120]]
        rec.log(f"plots/cable_mm/{name}", rr.SeriesLines(names=name, colors=color), static=True)
        rec.log(f"plots/following_error_mm/{name}", rr.SeriesLines(names=name, colors=color), static=True)
    if station:
        log_station(rec, station)
