"""The sampling station (`configs/station.toml`): schema, validation and the derived world geometry."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np

from services.common.config import load_toml
from services.station import geometry as g
from services.station.geometry import FloatArray

Mm = Annotated[float, msgspec.Meta(ge=-5_000.0, le=5_000.0)]
PosMm = Annotated[float, msgspec.Meta(gt=0.0, le=2_000.0)]
Deg = Annotated[float, msgspec.Meta(ge=-360.0, le=360.0)]
Vec3 = Annotated[list[Mm], msgspec.Meta(min_length=3, max_length=3)]
Vec2 = Annotated[list[Mm], msgspec.Meta(min_length=2, max_length=2)]
Size2 = Annotated[list[PosMm], msgspec.Meta(min_length=2, max_length=2)]
Size3 = Annotated[list[PosMm], msgspec.Meta(min_length=3, max_length=3)]
Stiffness = Annotated[float, msgspec.Meta(gt=0.0, le=1_000.0)]  # N/mm
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_\-]+$")]
MarkerId = Annotated[int, msgspec.Meta(ge=0, le=999)]


class Placement(msgspec.Struct, forbid_unknown_fields=True):
    """A pose on the floor plan: position and a rotation about the world z axis (up)."""

    xyz_mm: Vec3
    yaw_deg: Deg = 0.0

    def matrix(self) -> FloatArray:
        return g.transform(g.rot_z(math.radians(self.yaw_deg)), self.xyz_mm)


class MarkerSpec(msgspec.Struct, forbid_unknown_fields=True):
    """A square fiducial on an object: centre, face normal and image-up direction in the object frame."""

    id: MarkerId
    size_mm: Annotated[float, msgspec.Meta(gt=1.0, le=500.0)]
    xyz_mm: Vec3
    normal: Vec3
    up: Vec3


class Stage(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The mobile platform with a lift that carries the robot (see docs/station.md)."""

    # Robot base axes in the stage frame (x forward, y left, z up). The paper puts the first sheet's
    # width along gravity, so section 1 bends sideways and section 2 up/down: base y points down.
    base_x: Vec3 = msgspec.field(default_factory=lambda: [0.0, -1.0, 0.0])
    base_z: Vec3 = msgspec.field(default_factory=lambda: [1.0, 0.0, 0.0])
    # Largest offset from a station's nominal pose along each robot base axis (fine moves).
    travel_mm: Annotated[list[PosMm], msgspec.Meta(min_length=3, max_length=3)] = msgspec.field(
        default_factory=lambda: [150.0, 150.0, 150.0]
    )


class StationPose(msgspec.Struct, forbid_unknown_fields=True):
    name: Name
    pose: Placement
    # The configuration this station is laid out for (deg): docs/station.md lists its margins.
    nominal_alpha_deg: Annotated[list[Deg], msgspec.Meta(min_length=4, max_length=4)]
    swab_held: bool = False


class Swab(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    length_mm: PosMm = 150.0
    # Distance of the break point from the head tip: the part that stays in the tube.
    breakpoint_mm: PosMm = 80.0
    head_length_mm: PosMm = 20.0
    head_diameter_mm: PosMm = 5.0
    shaft_diameter_mm: PosMm = 2.5


class Holder(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A block with vertical sleeves; swabs stand head down, handle up. Origin: top face centre."""

    name: Name = "swab_holder"
    pose: Placement
    size_mm: Size3
    sleeve_depth_mm: PosMm
    slots_mm: Annotated[list[Vec2], msgspec.Meta(min_length=1, max_length=20)]
    marker: MarkerSpec


class Patient(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Bite block and oropharynx. Origin: centre of the bite block's front face, x into the mouth, z up."""

    name: Name = "patient"
    pose: Placement
    flange_mm: Size2  # width, height of the bite block's front plate
    opening_mm: Size2  # width, height of the opening the swab passes through
    lips_mm: PosMm  # plate thickness: the lips sit this far behind the front face
    cavity_mm: Size2  # free width, height of the oral cavity behind the opening
    target_depth_mm: PosMm  # posterior pharyngeal wall behind the lips
    target_offset_mm: Vec2 = msgspec.field(default_factory=lambda: [0.0, 0.0])  # (y, z) of the target
    target_radius_mm: PosMm = 8.0  # region that counts as sampled
    surface_radius_mm: PosMm = 30.0  # extent of the contact surface
    stiffness_n_per_mm: Stiffness = 0.3
    sample_force_n: Annotated[float, msgspec.Meta(gt=0.0, le=20.0)] = 0.3
    sample_time_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 1.0
    marker: MarkerSpec


class Tube(msgspec.Struct, forbid_unknown_fields=True):
    name: Name
    xy_mm: Vec2


class Rack(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Test tubes standing in a rack. Origin: top plate centre, z up."""

    name: Name = "tube_rack"
    pose: Placement
    size_mm: Size3
    tubes: Annotated[list[Tube], msgspec.Meta(min_length=1, max_length=20)]
    rim_height_mm: Mm  # rim above the top plate
    inner_radius_mm: PosMm
    inner_depth_mm: PosMm  # rim to inner bottom
    bottom_stiffness_n_per_mm: Stiffness = 5.0
    break_angle_deg: Annotated[float, msgspec.Meta(gt=0.0, le=90.0)] = 25.0
    # Bending an unbroken swab at the rim loads the shaft against the tube wall once the tip touches it
    # (at about `bend_free_deg`); the tool's axial load cell sees that reaction, and it vanishes at the break.
    bend_free_deg: Annotated[float, msgspec.Meta(ge=0.0, le=90.0)] = 4.0
    bend_stiffness_n_per_deg: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.03
    marker: MarkerSpec


class Cup(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The suction cup and its pneumatics (gauge pressures: 0 is ambient, negative is vacuum)."""

    radius_mm: PosMm = 5.0
    seal_lateral_mm: PosMm = 1.5
    seal_gap_mm: PosMm = 0.5  # cup end may stop this short of the handle end and still seal
    seal_angle_deg: Annotated[float, msgspec.Meta(gt=0.0, le=45.0)] = 10.0
    stiffness_n_per_mm: Stiffness = 1.0  # bellows compression
    vacuum_kpa: Annotated[float, msgspec.Meta(ge=-100.0, le=-1.0)] = -60.0
    open_kpa: Annotated[float, msgspec.Meta(ge=-100.0, le=0.0)] = -3.0  # pump on, nothing sealed
    hold_kpa: Annotated[float, msgspec.Meta(ge=-100.0, le=0.0)] = -20.0  # vacuum needed to pick up
    release_kpa: Annotated[float, msgspec.Meta(ge=-100.0, le=0.0)] = -12.0  # weaker: the swab drops
    pump_tau_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 0.15
    vent_tau_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 0.05
    leak_tau_s: Annotated[float, msgspec.Meta(gt=0.0, le=600.0)] = 3.0


class StationConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    stage: Stage = msgspec.field(default_factory=Stage)
    stations: Annotated[list[StationPose], msgspec.Meta(min_length=1, max_length=20)]
    swab: Swab = msgspec.field(default_factory=Swab)
    cup: Cup = msgspec.field(default_factory=Cup)
    holder: Holder
    patient: Patient
    rack: Rack


@dataclass(frozen=True)
class MarkerTruth:
    id: int
    object: str
    size_mm: float
    pose: FloatArray  # world


@dataclass(frozen=True)
class Station:
    """The configuration plus everything derived from it in the world frame (z up, mm)."""

    cfg: StationConfig
    stage_to_base: FloatArray  # rotation of the robot base in the stage frame (4x4)
    stations: dict[str, FloatArray]  # stage poses
    holder: FloatArray
    patient: FloatArray
    rack: FloatArray
    markers: tuple[MarkerTruth, ...]
    slots: tuple[FloatArray, ...]  # world pose of each swab standing in the holder (handle-end frame)
    tube_rims: dict[str, FloatArray]  # world rim centre of each tube

    def base_pose(self, stage_pose: FloatArray) -> FloatArray:
        """World pose of the robot base for a stage pose."""
        return np.asarray(stage_pose @ self.stage_to_base)

    def station_base(self, name: str) -> FloatArray:
        return self.base_pose(self.stations[name])

    def target(self) -> tuple[FloatArray, FloatArray]:
        """World point of the oropharynx target and its outward surface normal."""
        p = self.cfg.patient
        lips = p.lips_mm
        c = g.apply(self.patient, [lips + p.target_depth_mm, *p.target_offset_mm])
        return c, self.patient[:3, :3] @ np.array([-1.0, 0.0, 0.0])


def _marker(obj: FloatArray, m: MarkerSpec, name: str) -> MarkerTruth:
    local = g.transform(g.frame_from_normal_up(m.normal, m.up), m.xyz_mm)
    return MarkerTruth(m.id, name, m.size_mm, obj @ local)


def build(cfg: StationConfig) -> Station:
    """Derive world geometry and check the facts the schema cannot (ValueError names the item)."""
    s = cfg.stage
    bx, bz = np.asarray(s.base_x, float), np.asarray(s.base_z, float)
    if abs(np.linalg.norm(bx) - 1) > 1e-6 or abs(np.linalg.norm(bz) - 1) > 1e-6 or abs(bx @ bz) > 1e-6:
        raise ValueError(f"stage.base_x {s.base_x} and base_z {s.base_z} must be orthonormal")
    stage_to_base = g.transform(np.column_stack([bx, np.cross(bz, bx), bz]), [0, 0, 0])
    names = [st.name for st in cfg.stations]
    if len(set(names)) != len(names):
        raise ValueError(f"station names must be unique, got {names}")
    ids = [cfg.holder.marker.id, cfg.patient.marker.id, cfg.rack.marker.id]
    if len(set(ids)) != len(ids):
        raise ValueError(f"marker ids must be unique, got {ids}")
    sw = cfg.swab
    if not sw.breakpoint_mm < sw.length_mm:
        raise ValueError(f"swab.breakpoint_mm {sw.breakpoint_mm} must be shorter than length_mm {sw.length_mm}")
    if cfg.holder.sleeve_depth_mm >= sw.length_mm:
        raise ValueError("holder.sleeve_depth_mm must be shorter than the swab")
    c = cfg.cup
    if not c.vacuum_kpa < c.hold_kpa < c.release_kpa < c.open_kpa + 1e-9:
        raise ValueError("cup pressures must satisfy vacuum_kpa < hold_kpa < release_kpa <= open_kpa")
    p = cfg.patient
    if p.opening_mm[0] >= p.flange_mm[0] or p.opening_mm[1] >= p.flange_mm[1]:
        raise ValueError("patient.opening_mm must be smaller than flange_mm")
    rk = cfg.rack
    if rk.inner_depth_mm <= sw.breakpoint_mm:
        raise ValueError("rack.inner_depth_mm must exceed swab.breakpoint_mm, or the swab cannot break inside")
    tnames = [t.name for t in rk.tubes]
    if len(set(tnames)) != len(tnames):
        raise ValueError(f"tube names must be unique, got {tnames}")
    holder, patient, rack = cfg.holder.pose.matrix(), p.pose.matrix(), rk.pose.matrix()
    # A standing swab: handle end up; its frame's z axis points from the handle toward the head (down).
    down = g.transform(np.diag([1.0, -1.0, -1.0]), [0, 0, 0])
    above = sw.length_mm - cfg.holder.sleeve_depth_mm
    slots = tuple(holder @ g.transform(np.eye(3), [x, y, above]) @ down for x, y in cfg.holder.slots_mm)
    rims = {t.name: g.apply(rack, [t.xy_mm[0], t.xy_mm[1], rk.rim_height_mm]) for t in rk.tubes}
    markers = (
        _marker(holder, cfg.holder.marker, cfg.holder.name),
        _marker(patient, p.marker, p.name),
        _marker(rack, rk.marker, rk.name),
    )
    return Station(
        cfg=cfg, stage_to_base=stage_to_base, stations={st.name: st.pose.matrix() for st in cfg.stations},
        holder=holder, patient=patient, rack=rack, markers=markers, slots=slots, tube_rims=rims,
    )


def load_station(path: str | Path) -> Station:
    cfg = load_toml(path, StationConfig)
    try:
        return build(cfg)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
