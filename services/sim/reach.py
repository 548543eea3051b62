"""Reachability of the station's task poses with the kinematics library (`python -m services.sim.reach`).

Backs the base-stage decision in docs/station.md: which task poses the robot reaches from each
station's nominal stage pose, how far it can move along its own tool axis without turning it, and
the stage offsets the procedure needs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from services.robot_model import ik
from services.robot_model import model as m
from services.robot_model.robot import DEFAULT_CONFIG, RobotModel, load_model
from services.station import geometry as g
from services.station.geometry import FloatArray
from services.station.station import Station, load_station

ROOT = Path(__file__).resolve().parents[2]
STANDOFF_MM = 20.0  # the nominal poses stop this far before each contact
TILT_DEG = 30.0  # break-off bend used in the check (above the rack's break angle)


@dataclass(frozen=True)
class TaskPose:
    station: str
    name: str
    point: FloatArray  # world, tool point (cup end, or swab tip when the swab is held)
    direction: FloatArray  # world, tool z axis
    swab_held: bool


@dataclass(frozen=True)
class Reach:
    station: str
    task: str
    from_station: str
    reachable: bool
    position_residual_mm: float
    direction_residual_deg: float
    limit_use: float  # max |alpha| / limit of the solution
    stage_offset_mm: list[float]  # offset (base axes) that puts the task point at the nominal tool point


def nominal_alpha(st: Station, name: str) -> FloatArray:
    spec = next(s for s in st.cfg.stations if s.name == name)
    return np.radians(spec.nominal_alpha_deg)


def nominal_tool(st: Station, model: RobotModel, name: str) -> FloatArray:
    """World tool pose at the station's nominal stage pose and configuration."""
    spec = next(s for s in st.cfg.stations if s.name == name)
    return st.station_base(name) @ m.tool_pose(model, nominal_alpha(st, name), spec.swab_held)


def task_poses(st: Station) -> list[TaskPose]:
    """Seal on each handle, swab tip on the throat target, swab 85 mm into each tube and bent there."""
    out = [
        TaskPose("swab_holder", f"seal slot {i}", s[:3, 3].copy(), s[:3, 2].copy(), False)
        for i, s in enumerate(st.slots)
    ]
    target, n = st.target()
    out.append(TaskPose("patient", "swab on target", target, -n, True))
    up = st.rack[:3, 2]
    depth = st.cfg.swab.breakpoint_mm + 5.0
    for name, rim in st.tube_rims.items():
        out.append(TaskPose("tube_rack", f"insert {name}", rim - up * depth, -up, True))
    return out


def stage_offset(st: Station, model: RobotModel, t: TaskPose) -> FloatArray:
    """Stage offset (base axes) that brings the nominal tool point onto the task point."""
    tool = nominal_tool(st, model, t.station)
    R = st.station_base(t.station)[:3, :3]
    return np.asarray(R.T @ (t.point - tool[:3, 3]))


def solve_from(
    st: Station, model: RobotModel, t: TaskPose, base: FloatArray, alpha0: FloatArray, dir_tol_deg: float
) -> ik.IkResult:
    to_base = g.inv(base)
    return ik.solve_ik(
        model, g.apply(to_base, t.point), alpha0=alpha0, direction=to_base[:3, :3] @ t.direction,
        swab_held=t.swab_held, pos_tol_mm=0.05, dir_tol_rad=math.radians(dir_tol_deg),
    )


def reach_matrix(st: Station, model: RobotModel, dir_tol_deg: float = 3.0) -> list[Reach]:
    """Every task pose from every station's nominal base pose, without and with the stage offset."""
    out = []
    for t in task_poses(st):
        off = stage_offset(st, model, t)
        for src in st.stations:
            base = st.station_base(src)
            if src == t.station:
                # The stage puts the task point at the nominal tool point, then the robot finishes.
                base = base.copy()
                base[:3, 3] += base[:3, :3] @ off
            r = solve_from(st, model, t, base, nominal_alpha(st, src), dir_tol_deg)
            out.append(Reach(
                station=t.station, task=t.name, from_station=src, reachable=r.reachable,
                position_residual_mm=round(r.position_residual_mm, 3),
                direction_residual_deg=round(math.degrees(r.direction_residual_rad), 3),
                limit_use=round(float(np.max(np.abs(r.alpha) / model.limit)), 3),
                stage_offset_mm=[round(float(v), 1) for v in off] if src == t.station else [],
            ))
    return out


def axial_travel(
    model: RobotModel, alpha0: FloatArray, swab_held: bool, dir_tol_deg: float, step_mm: float = 1.0,
    max_mm: float = 150.0,
) -> tuple[float, float]:
    """How far the tool point moves back/forward along its own axis with the axis held within tol."""
    T0 = m.tool_pose(model, alpha0, swab_held)
    p0, u = T0[:3, 3], T0[:3, 2]
    out = []
    for sign in (-1.0, 1.0):
        a, s = alpha0.copy(), 0.0
        while s < max_mm:
            r = ik.track_ik(model, p0 + sign * (s + step_mm) * u, a, direction=u, swab_held=swab_held,
                            pos_tol_mm=0.01, dir_tol_rad=math.radians(dir_tol_deg))
            if not r.reachable or float(np.abs(r.alpha - a).max()) > 0.1:
                break
            a, s = r.alpha, s + step_mm
        out.append(s)
    return out[0], out[1]


def point_along(model: RobotModel, alpha0: FloatArray, direction: FloatArray, swab_held: bool) -> FloatArray:
    """Configuration nearest alpha0 whose tool axis is `direction` (base frame); position is left free."""

    def fun(a: FloatArray) -> FloatArray:
        return np.concatenate([m.tool_pose(model, a, swab_held)[:3, 2] - direction, 0.01 * (a - alpha0)])

    sol = least_squares(fun, alpha0, bounds=(-model.limit, model.limit))
    return np.asarray(sol.x, dtype=np.float64)


def pose_for(
    st: Station, model: RobotModel, stage_pose: FloatArray, point: FloatArray, direction: FloatArray,
    swab_held: bool, alpha0: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Split a world tool pose between robot and stage: the robot turns the tool axis to `direction`
    (configuration nearest alpha0), the stage carries it to `point`. Returns (alpha, stage position)."""
    R = st.base_pose(stage_pose)[:3, :3]
    a = point_along(model, alpha0, R.T @ np.asarray(direction, dtype=np.float64), swab_held)
    T = m.tool_pose(model, a, swab_held)
    # The stage -> base transform is a pure rotation, so stage and base share their origin.
    return a, np.asarray(point - R @ T[:3, 3])


def break_tilt(st: Station, model: RobotModel, tube: str, tilt_deg: float = TILT_DEG) -> list[dict[str, object]]:
    """Bend the inserted swab about the rim: the robot turns the tool axis, the stage keeps the swab
    through the rim (rigid-swab picture). Per tilt direction: axis error and the stage offset it needs."""
    up, rim = st.rack[:3, 2], st.tube_rims[tube]
    depth = st.cfg.swab.breakpoint_mm + 5.0
    nominal = st.station_base("tube_rack")
    R = nominal[:3, :3]
    a0 = nominal_alpha(st, "tube_rack")
    travel = np.asarray(st.cfg.stage.travel_mm)
    res: list[dict[str, object]] = []
    for label, axis in (("+x", st.rack[:3, 0]), ("-x", -st.rack[:3, 0]), ("+y", st.rack[:3, 1]),
                        ("-y", -st.rack[:3, 1])):
        d = g.rot_axis(axis, math.radians(tilt_deg)) @ -up
        a = point_along(model, a0, R.T @ d, True)
        T = m.tool_pose(model, a, True)
        # Stage offset that puts this configuration's swab tip where the bent swab's tip must be.
        off = R.T @ (rim + d * depth - nominal[:3, 3]) - T[:3, 3]
        res.append({
            "axis": label, "direction_residual_deg": round(math.degrees(g.angle_between(T[:3, 2], R.T @ d)), 3),
            "limit_use": round(float(np.max(np.abs(a) / model.limit)), 3),
            "stage_offset_mm": [round(float(v), 1) for v in off],
            "within_travel": bool(np.all(np.abs(off) <= travel)),
        })
    return res


def report(st: Station, model: RobotModel) -> dict[str, object]:
    travel = {}
    for spec in st.cfg.stations:
        a = nominal_alpha(st, spec.name)
        travel[spec.name] = {f"tol_{tol:g}_deg": axial_travel(model, a, spec.swab_held, tol) for tol in (1.0, 3.0)}
    return {
        "reach": [asdict(r) for r in reach_matrix(st, model)],
        "axial_travel_mm": travel,
        "break_tilt": break_tilt(st, model, st.cfg.rack.tubes[0].name),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--station", default=str(ROOT / "configs/station.toml"))
    ap.add_argument("--robot", default=str(DEFAULT_CONFIG))
    ap.add_argument("--json", default=None, help="also write the report here")
    args = ap.parse_args(argv)
    st, model = load_station(args.station), load_model(args.robot)
    rep = report(st, model)
    out = sys.stdout
    out.write(f"{'task':<18} {'from':<12} {'ok':<3} {'pos mm':>8} {'dir deg':>8} {'limit':>6}  stage offset mm\n")
    for r in rep["reach"]:  # type: ignore[attr-defined]
        out.write(f"{r['task']:<18} {r['from_station']:<12} {'yes' if r['reachable'] else 'no':<3} "
                  f"{r['position_residual_mm']:>8.2f} {r['direction_residual_deg']:>8.2f} {r['limit_use']:>6.2f}  "
                  f"{r['stage_offset_mm']}\n")
    out.write("\naxial travel along the tool axis (back, forward) mm:\n")
    for k, v in rep["axial_travel_mm"].items():  # type: ignore[attr-defined]
        out.write(f"  {k:<12} {v}\n")
    out.write(f"\nbreak-off bend {TILT_DEG} deg about the rim: {rep['break_tilt']}\n")
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
