"""foxglove.SceneUpdate messages: the station's objects (world frame) and the robot's backbone (base frame)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.station.station import Station

from . import foxglove_msgs as fx

SECTION_COLOURS = ((0.20, 0.55, 0.90), (0.95, 0.55, 0.15), (0.25, 0.70, 0.35), (0.85, 0.25, 0.30))
BACKBONE_THICKNESS_M = 0.02  # drawn width of the continuum sections (the sheets are about 20 mm wide)
_STILL = fx.Duration(sec=0, nsec=0)  # lifetime 0: an entity stays until replaced by its id


def _colour(rgb: Sequence[float], a: float = 1.0) -> fx.Color:
    return fx.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _pose(T_mm: np.ndarray) -> fx.Pose:
    x, y, z, w = fx.quaternion(T_mm)
    p = [float(v) / 1000 for v in T_mm[:3, 3]]  # msgspec encodes Python floats, not numpy's
    return fx.Pose(position=fx.Vector3(x=p[0], y=p[1], z=p[2]),
                   orientation=fx.Quaternion(x=x, y=y, z=z, w=w))


def _box(obj_mm: np.ndarray, centre_mm: Sequence[float], size_mm: Sequence[float], rgb: Sequence[float],
         a: float = 0.8) -> fx.CubePrimitive:
    """A box in an object's frame: `centre_mm` in that frame, axes along the object's."""
    T = np.asarray(obj_mm, dtype=np.float64).copy()
    T[:3, 3] = T[:3, 3] + T[:3, :3] @ np.asarray(centre_mm, dtype=np.float64)
    sx, sy, sz = (float(v) / 1000 for v in size_mm)
    return fx.CubePrimitive(pose=_pose(T), size=fx.Vector3(x=sx, y=sy, z=sz), color=_colour(rgb, a))


def _entity(eid: str, frame: str, stamp_ns: int, **prims: object) -> fx.SceneEntity:
    return fx.SceneEntity(timestamp=fx.Time.of_ns(stamp_ns), frame_id=frame, id=eid, lifetime=_STILL,
                          frame_locked=True, **prims)  # type: ignore[arg-type]


def station_scene(station: Station, stamp_ns: int) -> fx.SceneUpdate:
    """The holder, the tube rack and the patient's bite block as boxes in the world frame (sent once)."""
    c = station.cfg
    hx, hy, hz = c.holder.size_mm
    rx, ry, rz = c.rack.size_mm
    fw, fh = c.patient.flange_mm
    lips = c.patient.lips_mm
    grey, tan, pink = (0.6, 0.6, 0.65), (0.80, 0.70, 0.50), (0.90, 0.60, 0.60)
    ents = [
        _entity(c.holder.name, "world", stamp_ns, cubes=[_box(station.holder, [0, 0, -hz / 2], [hx, hy, hz], tan)]),
        _entity(c.rack.name, "world", stamp_ns, cubes=[_box(station.rack, [0, 0, -rz / 2], [rx, ry, rz], grey)]),
        # The bite block's front plate: its origin is the front face centre, x into the mouth.
        _entity(c.patient.name, "world", stamp_ns,
                cubes=[_box(station.patient, [lips / 2, 0, 0], [lips, fw, fh], pink)]),
    ]
    return fx.SceneUpdate(entities=ents)


def backbone_scene(backbone_mm: Sequence[Sequence[float]], section_end_index: Sequence[int],
                   stamp_ns: int) -> fx.SceneUpdate:
    """The robot's backbone in the base frame, one coloured line strip per section."""
    lines, start = [], 0
    for i, end in enumerate(section_end_index):
        pts = backbone_mm[start:end + 1]
        start = end
        if len(pts) < 2:
            continue
        lines.append(fx.LinePrimitive(
            type=0, pose=_pose(np.eye(4)), thickness=BACKBONE_THICKNESS_M, scale_invariant=False,
            points=[fx.Point3(x=float(p[0]) / 1000, y=float(p[1]) / 1000, z=float(p[2]) / 1000) for p in pts],
            color=_colour(SECTION_COLOURS[i % len(SECTION_COLOURS)])))
    return fx.SceneUpdate(entities=[_entity("robot", "base", stamp_ns, lines=lines)])


__all__ = ["backbone_scene", "station_scene"]
