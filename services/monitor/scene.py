"""The station as a static scene: from the simulator's station library when present, else any TOML tables."""

from __future__ import annotations

import logging
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from .decode import is_pose, is_vec3

log = logging.getLogger(__name__)

GREY = [[150, 150, 170]]
MAX_STATION_OBJECTS = 200
_CENTER_KEYS = ("position_mm", "center_mm", "centre_mm", "xyz_mm", "origin_mm", "pos_mm")
_SIZE_KEYS = ("size_mm", "dims_mm", "dimensions_mm", "extent_mm")
_RPY_KEYS = ("rpy_deg", "orientation_rpy_deg", "rotation_rpy_deg")


def quat(R: np.ndarray) -> rr.Quaternion:
    """xyzw quaternion of a rotation matrix."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return rr.Quaternion(xyzw=[x, y, z, w])


def _box(rec: rr.RecordingStream, entity: str, T: np.ndarray, size: list[float], label: str,
         top_origin: bool = True) -> None:
    """A box placed by pose T; `top_origin`: T sits at the top face centre (holder, rack)."""
    c = T @ np.array([0.0, 0.0, -size[2] / 2 if top_origin else 0.0, 1.0])
    rec.log(entity, rr.Boxes3D(centers=[c[:3]], half_sizes=[[s / 2 for s in size]], quaternions=[quat(T[:3, :3])],
                               labels=[label], colors=GREY), static=True)


def _sim_station(rec: rr.RecordingStream, path: Path) -> tuple[int, np.ndarray | None]:
    """The station through `services.sim.station` (world frame, z up): objects, tubes, swabs, markers."""
    from services.station.station import load_station

    st = load_station(path)
    cfg = st.cfg
    _box(rec, "world/station/holder", st.holder, list(cfg.holder.size_mm), cfg.holder.name)
    _box(rec, "world/station/rack", st.rack, list(cfg.rack.size_mm), cfg.rack.name)
    p = cfg.patient
    plate = st.patient @ np.array([[1, 0, 0, p.lips_mm / 2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    _box(rec, "world/station/patient", plate, [p.lips_mm, *p.flange_mm], p.name, top_origin=False)
    target, normal = st.target()
    rec.log("world/station/patient/target", rr.Points3D([target], radii=p.target_radius_mm, colors=[[230, 60, 60]],
                                                        labels=["target"]), static=True)
    rec.log("world/station/patient/target_normal",
            rr.Arrows3D(origins=[target], vectors=[20.0 * normal], colors=[[230, 60, 60]]), static=True)
    rims = st.tube_rims
    rec.log("world/station/rack/tubes", rr.Points3D(list(rims.values()), radii=cfg.rack.inner_radius_mm,
                                                    labels=list(rims), colors=GREY), static=True)
    slots = [[T[:3, 3], T[:3, 3] + cfg.swab.length_mm * T[:3, 2]] for T in st.slots]
    rec.log("world/station/holder/slots", rr.LineStrips3D(slots, radii=1.0, colors=[[245, 245, 235]]), static=True)
    for m in st.markers:
        rec.log(f"world/station/markers/{m.id}", rr.Transform3D(translation=m.pose[:3, 3], mat3x3=m.pose[:3, :3]),
                rr.Boxes3D(half_sizes=[[m.size_mm / 2, m.size_mm / 2, 0.3]], labels=[f"{m.object} #{m.id}"],
                           colors=[[20, 20, 20]]), static=True)
    bases = {name: st.base_pose(T) for name, T in st.stations.items()}
    rec.log("world/station/stage_poses", rr.Points3D([b[:3, 3] for b in bases.values()], radii=4.0,
                                                     labels=list(bases), colors=[[90, 90, 200]]), static=True)
    home = bases.get("home", next(iter(bases.values()), None))
    return 6 + len(st.markers), home


def _rpy_matrix(rpy_deg: list[float]) -> np.ndarray:
    r, p, y = (math.radians(v) for v in rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _placement(table: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """(translation, rotation) of a table: a 4x4 `pose`, or a position (+ roll/pitch/yaw)."""
    pose = table.get("pose")
    if is_pose(pose):
        T = np.asarray(pose, dtype=float).reshape(4, 4)
        return T[:3, 3], T[:3, :3]
    if isinstance(pose, dict) and (inner := _placement(pose)) is not None:
        return inner
    for k in _CENTER_KEYS:
        if is_vec3(table.get(k)):
            rpy = next((table[r] for r in _RPY_KEYS if is_vec3(table.get(r))), [0.0, 0.0, table.get("yaw_deg", 0.0)])
            return np.asarray(table[k], dtype=float), _rpy_matrix(rpy)
    return None


def station_objects(data: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """Every table that places something, with a path-like name (`rack/tubes/t1`)."""
    out: list[tuple[str, dict[str, Any]]] = []

    def walk(obj: Any, path: str) -> None:
        if len(out) >= MAX_STATION_OBJECTS:
            return
        if isinstance(obj, list):
            for i, item in enumerate(obj):
                name = item.get("name") if isinstance(item, dict) else None
                walk(item, f"{path}/{name if isinstance(name, str) else i}")
        elif isinstance(obj, dict):
            placed = path and _placement(obj) is not None
            if placed:
                out.append((path.strip("/"), obj))
            for k, v in obj.items():
                if isinstance(v, dict | list) and not (placed and k == "pose"):
                    walk(v, f"{path}/{k}")

    walk(data, "")
    return out


def _generic_station(rec: rr.RecordingStream, path: Path) -> int:
    """Any station file: tables with a position become points, with a size boxes (their own frame)."""
    n = 0
    for name, table in station_objects(tomllib.loads(path.read_text())):
        placed = _placement(table)
        assert placed is not None
        t, R = placed
        leaf = name.rsplit("/", 1)[-1]
        size = next((table[k] for k in _SIZE_KEYS if is_vec3(table.get(k))), None)
        entity = f"world/station/{name}"
        if size is not None:
            rec.log(entity, rr.Boxes3D(centers=[t], half_sizes=[[s / 2 for s in size]], labels=[leaf],
                                       quaternions=[quat(R)], colors=GREY), static=True)
        else:
            r = table.get("radius_mm")
            rec.log(entity, rr.Points3D([t], radii=float(r) if isinstance(r, int | float) else 3.0, labels=[leaf],
                                        colors=GREY), static=True)
        n += 1
    return n


def log_station(rec: rr.RecordingStream, path: str | Path) -> np.ndarray | None:
    """Log the station under `world/station` (static); returns the robot base's home pose when known."""
    p = Path(path)
    if not p.is_file():
        log.info("monitor: no station file %s: the scene shows the robot only", p)
        return None
    base: np.ndarray | None = None
    try:
        try:
            n, base = _sim_station(rec, p)
        except ImportError:
            n = _generic_station(rec, p)
        except ValueError as exc:  # not the simulator's schema: show what can be placed
            log.info("monitor: %s is not a simulator station (%s): generic objects", p, str(exc).splitlines()[0])
            n = _generic_station(rec, p)
    except (OSError, ValueError, tomllib.TOMLDecodeError) as exc:
        log.warning("monitor: station file %s not shown: %s", p, exc)
        return None
    log.info("monitor: %d station objects from %s", n, p)
    return base
