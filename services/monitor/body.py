"""The robot drawn as it is built: four spring-steel sheets of their real width and thickness, connectors, cup, swab."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr

from services.robot_model import model as rm
from services.robot_model.robot import DEFAULT_CONFIG as DEFAULT_ROBOT
from services.robot_model.robot import RobotModel, load_model

from .camera import Intrinsics, load_intrinsics
from .config import BodyParams

FloatArray = npt.NDArray[np.float64]

# The bending-angle plot's colours, so a section and its curve match.
SECTION_COLORS = np.array([[230, 80, 60], [220, 200, 40], [50, 180, 160], [140, 90, 220]], dtype=np.uint8)
CONNECTOR_COLOR = [205, 205, 215]
SWAB_COLOR = [250, 250, 225]


def quats_xyzw(R: FloatArray) -> FloatArray:
    """xyzw quaternions of a batch of rotation matrices (N,3,3)."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    w = np.sqrt(np.maximum(0.0, 1.0 + R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2])) / 2
    x = np.copysign(np.sqrt(np.maximum(0.0, 1.0 + R[:, 0, 0] - R[:, 1, 1] - R[:, 2, 2])) / 2, R[:, 2, 1] - R[:, 1, 2])
    y = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - R[:, 0, 0] + R[:, 1, 1] - R[:, 2, 2])) / 2, R[:, 0, 2] - R[:, 2, 0])
    z = np.copysign(np.sqrt(np.maximum(0.0, 1.0 - R[:, 0, 0] - R[:, 1, 1] + R[:, 2, 2])) / 2, R[:, 1, 0] - R[:, 0, 1])
    return np.stack([x, y, z, w], axis=1)


def _rz(t: float) -> FloatArray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: FloatArray) -> FloatArray:
    """(N,3,3) rotations about y."""
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


@dataclass(frozen=True)
class Sheet:
    """One section's sheet as boxes along its arc: box x = thickness, y = width (the bending axis), z = the arc."""

    centers: FloatArray  # (n,3) in the robot base frame
    quats: FloatArray  # (n,4) xyzw
    half_sizes: FloatArray  # (n,3)


@dataclass(frozen=True)
class Body:
    sheets: list[Sheet]
    connector_centers: FloatArray  # (4,3): each section's upper connector
    connector_quats: FloatArray  # (4,4)
    section_ends: FloatArray  # (4,4,4) base-frame pose of each section end (as model.section_frames)


def body(model: RobotModel, p: BodyParams, alpha: npt.ArrayLike) -> Body:
    """Sheets and connectors for bending angles `alpha`, with the same arc model as the kinematics."""
    a = np.asarray(alpha, dtype=float)
    n = p.segments_per_section
    t = np.arange(n + 1) / n
    acc = np.eye(4)
    sheets, centers, quats, ends = [], [], [], []
    for i in range(len(a)):
        S, d, theta = model.S[i], model.d[i], model.theta[i]
        phi = t * a[i]
        # Constant curvature in the section's bending plane (theta about z); the sheet bends about local y.
        u, w = t * S * rm.g1(phi), t * S * rm.g2(phi)
        ct, st = np.cos(theta), np.sin(theta)
        pts = (np.stack([ct * u, st * u, w], axis=1) @ acc[:3, :3].T) + acc[:3, 3]
        seg = np.diff(pts, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        Rt = acc[:3, :3] @ _rz(theta)
        R_mid = Rt @ _ry(0.5 * (phi[:-1] + phi[1:]))
        half = np.column_stack([np.full(n, p.sheet_thickness_mm[i] / 2), np.full(n, p.sheet_width_mm / 2),
                                lengths / 2])
        sheets.append(Sheet(centers=0.5 * (pts[:-1] + pts[1:]), quats=quats_xyzw(R_mid), half_sizes=half))
        R_end = (Rt @ _ry(np.array([a[i]]))[0]) @ _rz(-theta)
        z = R_end[:, 2]
        centers.append(pts[-1] + z * d / 2)
        quats.append(quats_xyzw(R_end)[0])
        acc = np.eye(4)
        acc[:3, :3], acc[:3, 3] = R_end, pts[-1] + z * d
        ends.append(acc.copy())
    return Body(sheets=sheets, connector_centers=np.array(centers), connector_quats=np.array(quats),
                section_ends=np.array(ends))


def log_body(log: Callable[..., Any], model: RobotModel, p: BodyParams, alpha: npt.ArrayLike) -> None:
    """Log the sheets (one entity, `world/robot/sheets`, named per section on hover) and the connectors via `log`.

    Two log calls per state: the sheets of all four sections go in one Boxes3D, as one call costs more
    than its data here.
    """
    b = body(model, p, alpha)
    n = p.segments_per_section
    log("world/robot/sheets",
        rr.Boxes3D(centers=np.concatenate([s.centers for s in b.sheets]),
                   half_sizes=np.concatenate([s.half_sizes for s in b.sheets]),
                   quaternions=np.concatenate([s.quats for s in b.sheets]),
                   colors=np.repeat(SECTION_COLORS[: len(b.sheets)], n, axis=0), fill_mode="solid",
                   labels=[name for name in model.section_names for _ in range(n)], show_labels=False))
    log("world/robot/connectors",
        rr.Cylinders3D(centers=b.connector_centers, quaternions=b.connector_quats, lengths=model.d,
                       radii=[p.connector_radius_mm], colors=[CONNECTOR_COLOR], fill_mode="solid"))


def static_body(rec: rr.RecordingStream, model: RobotModel, p: BodyParams) -> None:
    """What rides on fixed frames: the base disc, and the suction cup on the tip (its frame's z axis)."""
    rec.log("world/robot/base", rr.Cylinders3D(centers=[[0, 0, -5.0]], lengths=[10.0], radii=[p.connector_radius_mm],
                                               colors=[[90, 90, 100]], fill_mode="solid", labels=["robot"]),
            static=True)
    rec.log("world/robot/tip/cup", rr.Cylinders3D(centers=[[0, 0, model.cup_mm / 2]], lengths=[model.cup_mm],
                                                  radii=[p.cup_radius_mm], colors=[[60, 60, 70]],
                                                  fill_mode="solid"), static=True)


def swab_held(model: RobotModel, tip_pose: FloatArray, tool_pose: FloatArray) -> bool:
    """Whether the kinematics' own tool point lies at a held swab's head (it adds the swab only when held)."""
    offset = np.linalg.solve(tip_pose, tool_pose)[2, 3]
    return bool(offset > model.cup_mm + model.swab_mm / 2)


def swab_geometry(model: RobotModel, p: BodyParams) -> rr.Cylinders3D:
    """A held swab in the tip frame: the shaft from the cup, then the head ending at the tool point."""
    start, end = model.cup_mm, model.cup_mm + model.swab_mm
    head = min(p.swab_head_length_mm, model.swab_mm)
    shaft = end - head - start
    return rr.Cylinders3D(centers=[[0, 0, start + shaft / 2], [0, 0, end - head / 2]], lengths=[shaft, head],
                          radii=[p.swab_shaft_diameter_mm / 2, p.swab_head_diameter_mm / 2],
                          colors=[SWAB_COLOR], fill_mode="solid", labels=["swab"])


@dataclass(frozen=True)
class RobotView:
    """What the monitor draws the robot and the camera from."""

    model: RobotModel
    body: BodyParams
    intrinsics: Intrinsics | None


def load_view(robot: str | Path | None = None, vision: str | Path | None = None,
              params: BodyParams | None = None) -> RobotView:
    """The robot model (default: the package's configs/robot.toml), the drawing parameters and the camera."""
    model = load_model(robot or DEFAULT_ROBOT)
    return RobotView(model, params or BodyParams(), load_intrinsics(vision or DEFAULT_ROBOT.parent / "vision.toml"))
