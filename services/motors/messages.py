"""Messages the motors service publishes; other services import these types to decode them."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

import msgspec

from services.common.messages import Message, Mm, Name, ShortText

Steps = Annotated[int, msgspec.Meta(ge=-(2**40), le=2**40)]
VelocityMmS = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]


class MotorStatus(StrEnum):
    DISABLED = "disabled"
    IDLE = "idle"
    MOVING = "moving"
    HOMING = "homing"
    FAULT = "fault"
    ESTOP = "estop"


class MotorReading(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One motor as the drive reports it: integer steps are the truth, millimetres are derived."""

    name: Name
    cable: Name
    position_steps: Steps
    cable_mm: Mm
    velocity_mm_s: VelocityMmS
    target_mm: Mm
    following_error_mm: Mm


class MotorState(Message, kw_only=True):
    """`<prefix>/motors/state`, published at the control rate."""

    status: MotorStatus
    homed: bool
    motors: Annotated[list[MotorReading], msgspec.Meta(min_length=8, max_length=8)]
    active_cmd_id: str | None = None
    fault: ShortText | None = None

    def cable_mm(self) -> list[float]:
        return [m.cable_mm for m in self.motors]
