"""Robot description: TOML schema, loading, validation and the precomputed numeric model."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

N_SECTIONS = 4
N_CABLES = 8

Mm = Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)]
MmNonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=1000.0)]
MmSigned = Annotated[float, msgspec.Meta(ge=-1000.0, le=1000.0)]
Deg360 = Annotated[float, msgspec.Meta(ge=-360.0, le=360.0)]
BendDeg = Annotated[float, msgspec.Meta(gt=0.0, le=170.0)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=32)]


class Cable(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    name: Name
    radius_mm: Mm
    phi_deg: Deg360
    motor: Annotated[int, msgspec.Meta(ge=0, le=N_CABLES - 1)]


class Section(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    name: Name
    arc_length_mm: Mm
    connector_mm: MmNonNeg
    theta_deg: Deg360
    max_bend_deg: BendDeg
    cables: list[Cable]


class Tool(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    cup_length_mm: MmNonNeg
    swab_length_mm: MmNonNeg
    camera_position_mm: Annotated[list[MmSigned], msgspec.Meta(min_length=3, max_length=3)]
    camera_rpy_deg: Annotated[list[Deg360], msgspec.Meta(min_length=3, max_length=3)]


class Robot(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    name: Name
    sections: list[Section]
    tool: Tool


def validate_robot(robot: Robot) -> None:
    """Cross-field facts msgspec cannot express; raises ValueError naming the offending item."""
    if len(robot.sections) != N_SECTIONS:
        raise ValueError(f"robot needs exactly {N_SECTIONS} sections, got {len(robot.sections)}")
    names = [s.name for s in robot.sections]
    if len(set(names)) != len(names):
        raise ValueError(f"section names must be unique, got {names}")
    cables = [c for s in robot.sections for c in s.cables]
    if len(cables) != N_CABLES:
        raise ValueError(f"robot needs exactly {N_CABLES} cables in total, got {len(cables)}")
    cnames = [c.name for c in cables]
    if len(set(cnames)) != len(cnames):
        raise ValueError(f"cable names must be unique, got {cnames}")
    motors = sorted(c.motor for c in cables)
    if motors != list(range(N_CABLES)):
        raise ValueError(f"cable motor indices must be a permutation of 0..{N_CABLES - 1}, got {motors}")
    for s in robot.sections:
        if len(s.cables) != 2:
            raise ValueError(f"section {s.name!r} needs exactly 2 cables, got {len(s.cables)}")
        a, b = s.cables
        la = a.radius_mm * math.cos(math.radians(a.phi_deg - s.theta_deg))
        lb = b.radius_mm * math.cos(math.radians(b.phi_deg - s.theta_deg))
        # The pair's length difference is 2*(lb - la)*sin(alpha/2): it must be able to sense alpha.
        if abs(lb - la) < 1e-3:
            raise ValueError(
                f"section {s.name!r}: cables {a.name!r} and {b.name!r} have no antagonistic lever arm "
                f"in its bending plane (lever arms {la:.3f} and {lb:.3f} mm)"
            )


def load_robot(path: str | Path) -> Robot:
    """Decode and validate a robot TOML file; any problem raises ValueError naming file and field."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read robot description: {exc}") from exc
    try:
        robot = msgspec.toml.decode(raw, type=Robot)
    except msgspec.ValidationError as exc:
        raise ValueError(f"{p}: invalid robot description: {exc}") from exc
    except msgspec.DecodeError as exc:
        raise ValueError(f"{p}: malformed TOML: {exc}") from exc
    try:
        validate_robot(robot)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from exc
    return robot


def _rpy_matrix(rpy_rad: FloatArray) -> FloatArray:
    r, p, y = rpy_rad
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return np.asarray(rz @ ry @ rx, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class RobotModel:
    """Numeric arrays derived once from a Robot, shared by every kinematics function."""

    robot: Robot
    S: FloatArray  # (4,) arc lengths mm
    d: FloatArray  # (4,) connector thickness mm
    theta: FloatArray  # (4,) bending-plane angles rad
    limit: FloatArray  # (4,) max |alpha| rad
    section_names: tuple[str, ...]
    cable_names: tuple[str, ...]
    cable_section: npt.NDArray[np.int64]  # (8,) index of the section each cable ends at
    motor: npt.NDArray[np.int64]  # (8,) motor index of each cable
    mask: npt.NDArray[np.bool_]  # (8,4) cable passes through section i
    lever: FloatArray  # (8,4) r*cos(phi - theta_i), zero where the cable does not pass
    pairs: npt.NDArray[np.int64]  # (4,2) cable indices driving each section
    cup_mm: float
    swab_mm: float
    camera: FloatArray  # (4,4) camera pose in the tip frame

    @classmethod
    def from_robot(cls, robot: Robot) -> RobotModel:
        validate_robot(robot)
        secs = robot.sections
        S = np.array([s.arc_length_mm for s in secs], dtype=np.float64)
        d = np.array([s.connector_mm for s in secs], dtype=np.float64)
        theta = np.radians([s.theta_deg for s in secs]).astype(np.float64)
        limit = np.radians([s.max_bend_deg for s in secs]).astype(np.float64)
        cables = [(j, c) for j, s in enumerate(secs) for c in s.cables]
        cable_section = np.array([j for j, _ in cables], dtype=np.int64)
        r = np.array([c.radius_mm for _, c in cables])
        phi = np.radians([c.phi_deg for _, c in cables])
        mask = np.arange(N_SECTIONS)[None, :] <= cable_section[:, None]
        lever = np.where(mask, r[:, None] * np.cos(phi[:, None] - theta[None, :]), 0.0)
        cam = np.eye(4)
        cam[:3, :3] = _rpy_matrix(np.radians(robot.tool.camera_rpy_deg))
        cam[:3, 3] = robot.tool.camera_position_mm
        for a in (S, d, theta, limit, lever, cam):
            a.setflags(write=False)
        return cls(
            robot=robot,
            S=S,
            d=d,
            theta=theta,
            limit=limit,
            section_names=tuple(s.name for s in secs),
            cable_names=tuple(c.name for _, c in cables),
            cable_section=cable_section,
            motor=np.array([c.motor for _, c in cables], dtype=np.int64),
            mask=mask,
            lever=lever,
            pairs=np.arange(N_CABLES, dtype=np.int64).reshape(N_SECTIONS, 2),
            cup_mm=robot.tool.cup_length_mm,
            swab_mm=robot.tool.swab_length_mm,
            camera=cam,
        )


def load_model(path: str | Path) -> RobotModel:
    return RobotModel.from_robot(load_robot(path))


DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "robot.toml"
