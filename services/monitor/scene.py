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
    """A labelled box placed by pose T; `top_origin`: T sits at the top face centre (holder, rack)."""
    c = T @ np.array([0.0, 0.0, -size[2] / 2 if top_origin else 0.0, 1.0])
    rec.log(entity, rr.Boxes3D(centers=[c[:3]], half_sizes=[[s / 2 for s in size]], quaternions=[quat(T[:3, :3])],
                               labels=[label], colors=GREY, fill_mode="solid"), static=True)


def _bite_block(rec: rr.RecordingStream, patient: np.ndarray, lips: float, flange: list[float],
                opening: list[float]) -> None:
    """The bite block: a plate `lips` thick along the patient's x (into the mouth) with the mouth opening."""
    (fy, fz), (oy, oz) = flange, opening
    # Four bars around the opening, in the patient frame (origin at the front face centre).
    bars = [((fy + oy) / 4, 0.0, oy / 2, (fy - oy) / 2, oz), (-(fy + oy) / 4, 0.0, oy / 2, (fy - oy) / 2, oz),
            (0.0, (fz + oz) / 4, 0.0, fy, (fz - oz) / 2), (0.0, -(fz + oz) / 4, 0.0, fy, (fz - oz) / 2)]
    centers = [(patient @ np.array([lips / 2, y, z, 1.0]))[:3] for y, z, _, _, _ in bars]
    half = [[lips / 2, wy / 2, wz / 2] for _, _, _, wy, wz in bars]
    rec.log("world/station/patient", rr.Boxes3D(centers=centers, half_sizes=half, colors=[[120, 170, 220]],
                                                quaternions=[quat(patient[:3, :3])] * 4, fill_mode="solid",
                                                labels=["bite block"]), static=True)


def _sim_station(rec: rr.RecordingStream, path: Path) -> tuple[int, np.ndarray | None]:
    """The station through `services.station` (world frame, z up): objects, tubes, swab slots, markers.

    Only the holder, the rack and the bite block show their names: everything else is named on hover,
    so the labels never pile up on each other (the stage poses sit right above those objects).
    """
    from services.station.station import load_station

    st = load_station(path)
    cfg = st.cfg
    _box(rec, "world/station/holder", st.holder, list(cfg.holder.size_mm), cfg.holder.name)
    _box(rec, "world/station/rack", st.rack, list(cfg.rack.size_mm), cfg.rack.name)
    p = cfg.patient
    _bite_block(rec, st.patient, p.lips_mm, list(p.flange_mm), list(p.opening_mm))
    target, normal = st.target()
    rec.log("world/station/patient/target", rr.Points3D([target], radii=p.target_radius_mm, colors=[[230, 60, 60]],
                                                        labels=["target"], show_labels=False), static=True)
    rec.log("world/station/patient/target_normal",
            rr.Arrows3D(origins=[target], vectors=[20.0 * normal], colors=[[230, 60, 60]]), static=True)
    rk = cfg.rack
    rims = st.tube_rims
    # 16 x 100 mm tubes standing in the rack, rims `rim_height_mm` above its top plate.
    tube_len, tube_r = rk.inner_depth_mm + 3.0, rk.inner_radius_mm + 1.5
    axis = st.rack[:3, 2]
    rec.log("world/station/rack/tubes",
            rr.Cylinders3D(centers=[r - axis * tube_len / 2 for r in rims.values()], lengths=[tube_len],
                           radii=[tube_r], quaternions=[quat(st.rack[:3, :3])] * len(rims), labels=list(rims),
                           show_labels=False, colors=[[200, 220, 240]]), static=True)
    slots = [[T[:3, 3], T[:3, 3] + cfg.swab.length_mm * T[:3, 2]] for T in st.slots]
    rec.log("world/station/holder/slots", rr.LineStrips3D(slots, radii=cfg.swab.shaft_diameter_mm / 2,
                                                          colors=[[245, 245, 235]]), static=True)
    for m in st.markers:
        rec.log(f"world/station/markers/{m.id}", rr.Transform3D(translation=m.pose[:3, 3], mat3x3=m.pose[:3, :3]),
                rr.Boxes3D(half_sizes=[[m.size_mm / 2, m.size_mm / 2, 0.3]], labels=[f"{m.object} #{m.id}"],
                           show_labels=False, colors=[[20, 20, 20]], fill_mode="solid"), static=True)
    bases = {name: st.base_pose(T) for name, T in st.stations.items()}
    rec.log("world/station/stage_poses", rr.Points3D([b[:3, 3] for b in bases.values()], radii=4.0,
                                                     labels=list(bases), show_labels=False,
                                                     colors=[[90, 90, 200]]), static=True)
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
