"""The kinematics service's plan handler: a PlanRequest -> a Ruckig plan within the cables' limits -> PlanReply."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np

from services.common.bus import RequestFailed
from services.common.config import ConfigError, load_toml
from services.interfaces.kinematics import PlanMode, PlanReply, PlanRequest, Setpoint
from services.robot_model import model as m
from services.robot_model import plan as plan_mod
from services.robot_model.robot import RobotModel

log = logging.getLogger(__name__)


class _Motor(msgspec.Struct, kw_only=True):
    """The part of a motor's entry in configs/motors.toml that plans respect (the file's own bounds)."""

    cable: str
    max_velocity_mm_s: Annotated[float, msgspec.Meta(gt=0.0, le=1_000.0)]
    max_accel_mm_s2: Annotated[float, msgspec.Meta(gt=0.0, le=100_000.0)]
    max_jerk_mm_s3: Annotated[float, msgspec.Meta(gt=0.0, le=1e7)] = 10_000.0


class _Motors(msgspec.Struct, kw_only=True):
    motors: list[_Motor]


class _MotorsFile(msgspec.Struct, kw_only=True):
    motors: _Motors


def load_cable_limits(path: str | Path, model: RobotModel) -> plan_mod.CableLimits:
    """Each cable's speed, acceleration and jerk limits from the motors' config, in the model's cable order."""
    cfg = load_toml(path, _MotorsFile)
    by_cable = {mo.cable: mo for mo in cfg.motors.motors}
    missing = [c for c in model.cable_names if c not in by_cable]
    if missing:
        raise ConfigError(f"config {path}: no motor drives cable(s) {', '.join(missing)}")
    motors = [by_cable[c] for c in model.cable_names]
    return plan_mod.CableLimits(
        np.array([mo.max_velocity_mm_s for mo in motors]), np.array([mo.max_accel_mm_s2 for mo in motors]),
        np.array([mo.max_jerk_mm_s3 for mo in motors]))


def make_plan(model: RobotModel, req: PlanRequest, start: np.ndarray,
              cables: plan_mod.CableLimits | None) -> plan_mod.Plan:
    """The plan a request asks for; RequestFailed (`bad_request`, `plan_failed`) names what is wrong."""
    try:
        start = m.check_alpha(model, start, "start_alpha_rad")
        if req.mode is PlanMode.CARTESIAN:
            if req.target_mm is None:
                raise RequestFailed("bad_request", "a cartesian plan needs target_mm")
            if req.via_alpha_rad:
                raise RequestFailed("bad_request", "via_alpha_rad is for joint plans only")
            return plan_mod.plan_cartesian(
                model, start, req.target_mm, direction=req.direction, max_speed=req.max_speed_mm_s,
                max_accel=req.max_accel_mm_s2, max_jerk=req.max_jerk_mm_s3, rate_hz=req.rate_hz,
                cable_limits=cables, swab_held=req.swab_held,
            )
        if req.target_alpha_rad is None:
            raise RequestFailed("bad_request", "a joint plan needs target_alpha_rad")
        return plan_mod.plan_joint(
            model, start, req.target_alpha_rad, max_speed=req.max_speed_rad_s, max_accel=req.max_accel_rad_s2,
            max_jerk=req.max_jerk_rad_s3, rate_hz=req.rate_hz, via=req.via_alpha_rad, blend_via=req.blend,
            cable_limits=cables, swab_held=req.swab_held,
        )
    except plan_mod.PlanError as exc:
        raise RequestFailed("plan_failed", str(exc)) from exc
    except ValueError as exc:
        raise RequestFailed("bad_request", str(exc)) from exc


def reply(p: plan_mod.Plan, req: PlanRequest, stamp_ns: int, seq: int) -> PlanReply:
    points = [
        Setpoint(t_s=float(t), cable_mm=[float(c) for c in cab], alpha_rad=[float(a) for a in al])
        for t, cab, al in zip(p.t_s, p.cable_mm, p.alpha, strict=True)
    ]
    return PlanReply(
        id=req.id, stamp_ns=stamp_ns, seq=seq, rate_hz=req.rate_hz, duration_s=float(p.t_s[-1]), points=points,
        max_cable_speed_mm_s=float(np.max(p.max_cable_speed_mm_s)), via_t_s=[float(t) for t in p.via_t_s],
        limit_scale=float(min(1.0, p.scale)),
    )
