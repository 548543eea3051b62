"""Request, reply and state messages of the kinematics service."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

import msgspec

from services.common.messages import (
    AccelMmS2,
    AccelRadS2,
    Hz,
    Message,
    Mm,
    Pose,
    Rad,
    Reply,
    Request,
    Seq,
    SpeedMmS,
    SpeedRadS,
    UnitVec3,
    Vec3Mm,
)

Alpha4 = Annotated[list[Rad], msgspec.Meta(min_length=4, max_length=4)]
Cables8 = Annotated[list[Mm], msgspec.Meta(min_length=8, max_length=8)]
Points = Annotated[list[Vec3Mm], msgspec.Meta(max_length=2000)]
SmallMm = Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)]
SmallRad = Annotated[float, msgspec.Meta(ge=0.0, le=7.0)]
Samples = Annotated[int, msgspec.Meta(ge=2, le=100)]
JerkMmS3 = Annotated[float, msgspec.Meta(gt=0.0, le=1e7)]
JerkRadS3 = Annotated[float, msgspec.Meta(gt=0.0, le=100_000.0)]
MAX_VIA = 16  # via points of one plan (services/robot_model/plan.py MAX_VIA)


class FkRequest(Request, kw_only=True):
    """Exactly one of `alpha_rad` (bending angles) or `cable_mm` (the eight cable lengths)."""

    alpha_rad: Alpha4 | None = None
    cable_mm: Cables8 | None = None
    swab_held: bool = False
    samples_per_section: Samples = 8


class FkReply(Reply, kw_only=True):
    alpha_rad: Alpha4
    cable_mm: Cables8
    tip_pose: Pose
    tool_pose: Pose
    backbone_mm: Points
    section_end_index: Annotated[list[int], msgspec.Meta(min_length=4, max_length=4)]
    cable_residual_mm: SmallMm = 0.0


class IkRequest(Request, kw_only=True):
    """A tool-point target in the robot base frame, with an optional approach direction (tool z-axis).

    `alpha0_rad` is the configuration to stay near (continuity); when absent, the latest estimated state.
    """

    target_mm: Vec3Mm
    direction: UnitVec3 | None = None
    alpha0_rad: Alpha4 | None = None
    swab_held: bool = False


class IkReply(Reply, kw_only=True):
    alpha_rad: Alpha4
    cable_mm: Cables8
    tool_point_mm: Vec3Mm
    position_residual_mm: SmallMm
    direction_residual_rad: SmallRad


class PlanMode(StrEnum):
    CARTESIAN = "cartesian"
    JOINT = "joint"


class PlanRequest(Request, kw_only=True):
    """A move from `start_alpha_rad` (default: the latest estimated state) to a target (Ruckig, docs/motion.md).

    cartesian: the tool point moves on a straight line to `target_mm` (limits in mm/s, mm/s^2, mm/s^3);
    joint: the angles move to `target_alpha_rad` (limits per joint in rad/s, rad/s^2, rad/s^3), through the
    `via_alpha_rad` waypoints in order without stopping at them (`blend` false: at rest at each). Every plan
    also keeps each cable within its motor's speed, acceleration and jerk limits (scaling the limits down).
    """

    mode: PlanMode
    start_alpha_rad: Alpha4 | None = None
    target_mm: Vec3Mm | None = None
    direction: UnitVec3 | None = None
    target_alpha_rad: Alpha4 | None = None
    via_alpha_rad: Annotated[list[Alpha4], msgspec.Meta(max_length=MAX_VIA)] | None = None
    blend: bool = True
    max_speed_mm_s: SpeedMmS = 20.0
    max_accel_mm_s2: AccelMmS2 = 50.0
    max_jerk_mm_s3: JerkMmS3 = 2000.0
    max_speed_rad_s: SpeedRadS = 0.5
    max_accel_rad_s2: AccelRadS2 = 1.0
    max_jerk_rad_s3: JerkRadS3 = 50.0
    rate_hz: Hz = 50.0
    swab_held: bool = False


class Setpoint(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    t_s: Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)]
    cable_mm: Cables8
    alpha_rad: Alpha4


class PlanReply(Reply, kw_only=True):
    rate_hz: Hz
    duration_s: Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)]
    points: Annotated[list[Setpoint], msgspec.Meta(min_length=1, max_length=20_000)]
    max_cable_speed_mm_s: Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)]
    # When the plan passes each via point (same order as the request's `via_alpha_rad`).
    via_t_s: Annotated[list[Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)]], msgspec.Meta(max_length=MAX_VIA)] = (
        msgspec.field(default_factory=list))
    # The factor (0, 1] the requested limits were scaled by so that every cable stays within its motor's.
    limit_scale: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 1.0


class KinematicsState(Message, kw_only=True):
    """`<prefix>/kinematics/state`: the robot estimated from one motor state (same `stamp_ns`)."""

    source_seq: Seq
    alpha_rad: Alpha4
    cable_mm: Cables8
    tip_pose: Pose
    tool_pose: Pose
    backbone_mm: Points
    section_end_index: Annotated[list[int], msgspec.Meta(min_length=4, max_length=4)]
    cable_residual_mm: SmallMm
