"""Messages the motors service publishes and accepts; other services import these types to decode them."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

import msgspec

from services.common.messages import (
    Message,
    Mm,
    Name,
    Reply,
    Request,
    RequestId,
    Seconds,
    ShortText,
    SpeedMmS,
    StampNs,
)
from services.kinematics.messages import Setpoint

Steps = Annotated[int, msgspec.Meta(ge=-(2**40), le=2**40)]
VelocityMmS = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]
Cables8 = Annotated[list[Mm], msgspec.Meta(min_length=8, max_length=8)]
Steps8 = Annotated[list[Steps], msgspec.Meta(min_length=8, max_length=8)]
# Rounding of a commanded length to whole steps: at most half a step, far below a millimetre.
RoundingMm = Annotated[float, msgspec.Meta(ge=-10.0, le=10.0)]
Rounding8 = Annotated[list[RoundingMm], msgspec.Meta(min_length=8, max_length=8)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
MoveSeconds = Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)]


class MotorStatus(StrEnum):
    DISABLED = "disabled"
    IDLE = "idle"
    MOVING = "moving"
    HOMING = "homing"
    FAULT = "fault"
    ESTOP = "estop"


class MotorReading(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One motor as the drive reports it: integer steps are the truth, millimetres are derived.

    `setpoint_steps` is the applied command of this cycle (after rounding and limits), `target_*` the end
    of the active motion (or the held position), `target_rounding_mm` the requested target minus the
    applied one (whole steps), `following_error_mm` the previous cycle's setpoint minus the position.
    """

    name: Name
    cable: Name
    position_steps: Steps
    cable_mm: Mm
    velocity_mm_s: VelocityMmS
    target_mm: Mm
    following_error_mm: Mm
    setpoint_steps: Steps | None = None
    target_steps: Steps | None = None
    target_rounding_mm: RoundingMm = 0.0


class MotorState(Message, kw_only=True):
    """`<prefix>/motors/state`, published once per control cycle, stamped at the start of the cycle.

    `estop_ns` is when the latched e-stop was received (service clock): every state stamped at or after
    it has status `estop` and zero velocity. `overruns` counts control deadlines missed so far.
    """

    status: MotorStatus
    homed: bool
    motors: Annotated[list[MotorReading], msgspec.Meta(min_length=8, max_length=8)]
    active_cmd_id: str | None = None
    fault: ShortText | None = None
    enabled: bool = False
    active_client: Name | None = None
    estop_ns: StampNs | None = None
    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)] = 100.0
    overruns: Count = 0

    def cable_mm(self) -> list[float]:
        return [m.cable_mm for m in self.motors]


# --- commands: queryable `<prefix>/motors/cmd` ------------------------------------------------------
class Profile(StrEnum):
    TRAPEZOID = "trapezoid"
    SCURVE = "scurve"


class MotorCommandBase(Request, tag_field="cmd", kw_only=True):
    """Every command: `cmd` tag, `id`, `stamp_ns`, `seq`, and the commanding `client`.

    The client name is what the watchdog follows: `<prefix>/alive/<client>` must exist when a motion
    command arrives, and motion stops when it disappears or `<prefix>/safety/heartbeat` from it stops.
    """

    client: Name


class Enable(MotorCommandBase, tag="enable"):
    """Energise the drives and hold the current position (never moves)."""


class Disable(MotorCommandBase, tag="disable"):
    """Cut any motion and de-energise the drives."""


class Home(MotorCommandBase, tag="home"):
    """Run the homing routine: afterwards every motor is at step 0 (its `home_mm`)."""


class Move(MotorCommandBase, tag="move", kw_only=True):
    """Eight target cable lengths; all motors start together and arrive together.

    Give at most one of `duration_s` (arrive exactly then) or `speed_mm_s` (the fastest cable's peak speed);
    with neither, the fastest move the limits allow.
    """

    target_mm: Cables8
    duration_s: MoveSeconds | None = None
    speed_mm_s: SpeedMmS | None = None
    profile: Profile = Profile.TRAPEZOID


class Trajectory(MotorCommandBase, tag="trajectory", kw_only=True):
    """Time-stamped setpoints (the points of a `kinematics/plan` reply), interpolated at the control rate."""

    points: Annotated[list[Setpoint], msgspec.Meta(min_length=1, max_length=20_000)]


class Hold(MotorCommandBase, tag="hold"):
    """Freeze at the current position now (no deceleration ramp); not latched."""


class Stop(MotorCommandBase, tag="stop"):
    """Controlled deceleration of the active motion to rest, every motor within its acceleration limit."""


class ClearFault(MotorCommandBase, tag="clear_fault"):
    """Clear a latched fault or e-stop; the motors stay where they are."""


MotorCommand = Enable | Disable | Home | Move | Trajectory | Hold | Stop | ClearFault


class MotorReply(Reply, kw_only=True):
    """An accepted command (a rejection is an `ErrorReply` naming the reason; no motor moved).

    For `move` and `trajectory`: the applied final target in steps and mm, its step rounding, and the
    duration the motion will take.
    """

    cmd: Name
    accepted: bool = True
    status: MotorStatus
    target_steps: Steps8 | None = None
    target_mm: Cables8 | None = None
    rounding_mm: Rounding8 | None = None
    duration_s: Seconds | None = None


# --- events: `<prefix>/motors/events` ---------------------------------------------------------------
class EventKind(StrEnum):
    DONE = "done"
    FAULT = "fault"
    ESTOP = "estop"
    HOMED = "homed"
    CLEARED = "cleared"


class DoneReason(StrEnum):
    COMPLETED = "completed"
    STOPPED = "stopped"
    HELD = "held"
    ESTOP = "estop"
    WATCHDOG = "watchdog"
    FAULT = "fault"
    DISABLED = "disabled"


class MotorEvent(Message, kw_only=True):
    """A discrete event: a motion `done` (with `reason`), a fault, an e-stop, homing finished, cleared."""

    kind: EventKind
    cmd_id: RequestId | None = None
    cmd: Name | None = None
    reason: DoneReason | None = None
    detail: ShortText = ""
    position_steps: Steps8
