"""Messages of the world simulator: ground truth on `sim/world` and the simulated pneumatics.

Only simulated backends and tests may decode `WorldState`; the task runner and the vision code never do.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

import msgspec

from services.common.messages import (
    ForceN,
    Message,
    Mm,
    Name,
    Pose,
    PressureKpa,
    Reply,
    Request,
    Seconds,
    Seq,
    ShortText,
    StampNs,
    Vec3Mm,
)

Alpha4 = Annotated[list[Annotated[float, msgspec.Meta(ge=-3.2, le=3.2)]], msgspec.Meta(min_length=4, max_length=4)]
NonNegMm = Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)]
AngleDeg = Annotated[float, msgspec.Meta(ge=0.0, le=180.0)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**31)]
MarkerId = Annotated[int, msgspec.Meta(ge=0, le=999)]


class RobotTruth(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    motor_stamp_ns: StampNs  # stamp of the motor state the shape comes from (0: none yet, home shape)
    motor_seq: Seq
    alpha_model_rad: Alpha4  # what the controller's model makes of the cable lengths
    alpha_true_rad: Alpha4
    tip_pose_base: Pose  # true tip in the robot base frame
    tip_pose_world: Pose
    camera_pose_world: Pose
    model_tip_error_mm: NonNegMm  # |true tip - model tip|


class BaseTruth(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    station: Name  # the station whose nominal pose the offset is measured from
    pose_world: Pose  # robot base frame in the world
    offset_mm: Vec3Mm  # from the station's nominal pose, along the robot base axes
    moving: bool


class ToolTruth(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, omit_defaults=True):
    pump_on: bool
    vent_open: bool
    pressure_kpa: PressureKpa  # gauge: 0 ambient, negative vacuum
    sealed: bool  # the cup sits on a handle (or holds a swab) airtight
    holding: Name | None  # swab held by suction
    force_n: ForceN  # along the tool axis, positive when the tool is pushed back (compression)
    contact: Name | None  # what the force comes from
    # The load cell's output (bias, bandwidth, sample rate: [sim.force_sensor]); the tool head's sim backend adds
    # its noise. None (left out of the message, as before it existed): no sensor model, the true force is read.
    sensor_force_n: ForceN | None = None


class SwabStatus(StrEnum):
    IN_HOLDER = "in_holder"
    HELD = "held"
    IN_TUBE = "in_tube"  # released into a tube whole
    DROPPED = "dropped"


class HeadPiece(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The head end of a broken swab, left in a tube."""

    tube: Name
    pose_world: Pose  # frame at the break, z toward the head tip
    length_mm: NonNegMm


class SwabTruth(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A swab; its frame sits at the handle end with z along the shaft toward the head."""

    id: Name
    status: SwabStatus
    pose_world: Pose
    length_mm: NonNegMm  # of the piece attached to the handle (shorter once broken)
    broken: bool
    head: HeadPiece | None
    tube: Name | None  # tube the head is in (inserted, released or broken off)
    insertion_mm: NonNegMm  # length of swab below the tube rim
    bend_deg: AngleDeg  # held part vs tube axis while inserted
    sampled: bool
    sample_contact_s: Seconds
    peak_force_n: ForceN


class MarkerPose(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    id: MarkerId
    object: Name
    size_mm: Annotated[float, msgspec.Meta(gt=0.0, le=500.0)]
    pose_world: Pose  # marker frame: z out of the face, x right and y up in the marker image


class PatientTruth(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The moving patient ([sim.patient.motion]) and the pharyngeal wall's contact ([sim.patient.wall])."""

    t_s: Seconds  # the motion's time: the world's since the simulator started
    pose_world: Pose  # the patient frame (bite block front face centre, x into the mouth)
    offset_mm: Vec3Mm  # from the station's nominal pose, world axes
    velocity_mm_s: Annotated[list[Annotated[float, msgspec.Meta(ge=-1000.0, le=1000.0)]],
                             msgspec.Meta(min_length=3, max_length=3)]
    target_mm: Vec3Mm  # the throat target point, world
    penetration_mm: Mm  # of the held swab's tip into the wall (negative: clear; 0 with no swab held)
    wall_normal_n: ForceN  # the wall's push along its normal
    wall_friction_n: ForceN  # the friction's magnitude on the tip


class WorldState(Message, kw_only=True, omit_defaults=True):
    """`<prefix>/sim/world`: everything the simulator knows, published at `publish_hz`.

    Only `patient` has a default (None: a still patient, left out of the message, which is then byte for byte
    what it was before the field existed).
    """

    robot: RobotTruth
    base: BaseTruth
    tool: ToolTruth
    swabs: Annotated[list[SwabTruth], msgspec.Meta(max_length=64)]
    markers: Annotated[list[MarkerPose], msgspec.Meta(max_length=64)]
    collisions: Count
    last_collision: ShortText | None
    events: Annotated[list[ShortText], msgspec.Meta(max_length=32)]
    patient: PatientTruth | None = None


# --- the simulated pneumatics: `<prefix>/sim/tool/cmd` (driven by the vision `sim` sensor backend) ---
class PneumaticsRequest(Request, kw_only=True):
    pump_on: bool
    vent_open: bool


class PneumaticsReply(Reply, kw_only=True):
    pump_on: bool
    vent_open: bool


# The base stage is a device of its own (services/platform); the simulator plays its controller on the link
# of services/interfaces/sim_stage.py.
__all__ = [
    "BaseTruth", "HeadPiece", "MarkerPose", "Mm", "PatientTruth",
    "PneumaticsReply", "PneumaticsRequest", "RobotTruth", "SwabStatus", "SwabTruth", "ToolTruth", "WorldState",
]
