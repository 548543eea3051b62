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
    Seq,
    ShortText,
    StampNs,
    encode,
)
from services.interfaces.kinematics import Setpoint

Steps = Annotated[int, msgspec.Meta(ge=-(2**40), le=2**40)]
VelocityMmS = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]
Cables8 = Annotated[list[Mm], msgspec.Meta(min_length=8, max_length=8)]
Steps8 = Annotated[list[Steps], msgspec.Meta(min_length=8, max_length=8)]
# Rounding of a commanded length to whole steps: at most half a step, far below a millimetre.
RoundingMm = Annotated[float, msgspec.Meta(ge=-10.0, le=10.0)]
Rounding8 = Annotated[list[RoundingMm], msgspec.Meta(min_length=8, max_length=8)]
Velocity8 = Annotated[list[VelocityMmS], msgspec.Meta(min_length=8, max_length=8)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
# Every number that reaches the planner's arithmetic is bounded so that no overflow, underflow to zero or
# division by zero is reachable: a move lasts at least 1 ms and at most an hour (the planner also refuses a
# move that the speed makes last longer), and a requested speed is at least 0.01 mm/s (a 250 mm cable
# travel then takes 7 h, which the duration bound refuses cleanly).
MAX_MOTION_S = 3600.0
MoveSeconds = Annotated[float, msgspec.Meta(ge=0.001, le=MAX_MOTION_S)]
MoveSpeedMmS = Annotated[float, msgspec.Meta(ge=0.01, le=1_000.0)]
# The longest plan the procedure sends is 87 setpoints (the 45 deg joint moves between survey poses at
# 0.6 rad/s, 1.5 rad/s^2, 50 Hz: 1.72 s). The worst joint move its limits allow (-85 to +85 deg on every
# section) is 269 setpoints at 50 Hz and 2,674 at 500 Hz, the highest plan rate procedure.toml accepts.
# 4,000 keeps 1.5x above that worst case and bounds one request to ~1.5 MB and ~10 ms of preparation.
MAX_TRAJECTORY_POINTS = 4_000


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
    """`<prefix>/motors/state`: every control cycle's while anything moves, homes or changes, a keepalive at
    `idle_state_hz` at rest (`seq` counts the published ones); stamped at the start of its cycle.

    `estop_ns` is when the latched e-stop was received (service clock): every state stamped at or after
    it has status `estop` and zero velocity. `overruns` counts control deadlines missed so far.
    `decelerating`: the active motion is a stop ramp (stop command or deadman). `client_heard_ns`: while
    a motion runs, when its client was last heard (heartbeat or command; service clock), as the deadman
    sees it: the deadman stops the motion once that is `deadman_s` old.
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
    decelerating: bool = False
    client_heard_ns: StampNs | None = None

    def cable_mm(self) -> list[float]:
        return [m.cable_mm for m in self.motors]


# --- commands: queryable `<prefix>/motors/cmd` ------------------------------------------------------
class Profile(StrEnum):
    """A move's Ruckig profile: `scurve` jerk-limited (each motor's max_jerk_mm_s3), `trapezoid` only
    acceleration-limited (the jerk unbounded); both time-optimal within the limits (docs/motion.md)."""

    TRAPEZOID = "trapezoid"
    SCURVE = "scurve"


class MotorCommandBase(Request, tag_field="cmd", kw_only=True):
    """Every command: `cmd` tag, `id`, `stamp_ns`, `seq`, and the commanding `client`.

    The client name is what the deadman follows: `<prefix>/alive/<client>` must exist when a motion
    command arrives, and motion stops (controlled deceleration) when the token disappears or the client's
    `Heartbeat` on `<prefix>/safety/heartbeat` is older than `deadman_s`.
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
    speed_mm_s: MoveSpeedMmS | None = None
    profile: Profile = Profile.SCURVE


class Trajectory(MotorCommandBase, tag="trajectory", kw_only=True):
    """Time-stamped setpoints (the points of a `kinematics/plan` reply), interpolated at the control rate."""

    points: Annotated[list[Setpoint], msgspec.Meta(min_length=1, max_length=MAX_TRAJECTORY_POINTS)]


class Hold(MotorCommandBase, tag="hold"):
    """Freeze at the current position now (no deceleration ramp); not latched."""


class Stop(MotorCommandBase, tag="stop"):
    """Controlled deceleration of the active motion to rest, every motor within its acceleration limit.

    Never waits behind other requests, and cancels every motion command not started yet (rejected
    `cancelled`) that arrived before it, or that its client stamped earlier (sent before it, arriving
    after: a stop sent at a higher Zenoh priority overtakes a big trajectory in transit). Same for `hold`
    and `disable`; e-stops, faults and deadman stops cancel what arrived before them.
    """


# A latched fault or e-stop is not cleared here: only the operator may, on `<prefix>/safety/clear`
# (services/interfaces/safety.ClearLatch), a key of its own so access control can tell the two apart.
MotorCommand = Enable | Disable | Home | Move | Trajectory | Hold | Stop


class MotorReply(Reply, kw_only=True):
    """An accepted command (a rejection is an `ErrorReply` naming the reason; no motor moved).

    Acknowledged, not just received: the reply is sent after the control cycle that applied the command
    has commanded the drives and read them back, and carries what was measured in that cycle (`state_seq`
    and `measured_ns` name that cycle's `MotorState`): `status`, `position_steps` and `velocity_mm_s` per
    motor, `moving` (any measured velocity non-zero) and `decelerating` (a stop ramp is running);
    `received_ns` is when the command reached the service's command thread (so `measured_ns -
    received_ns` is the time the service itself took to apply it, transport excluded). So the
    reply to `stop` means the ramp to rest has started (`decelerating`; the `done` event with reason
    `stopped` follows when it ends, `duration_s` from now), or that nothing was moving (`moving` false);
    the reply to `hold` and `disable` means the motors are held (or de-energised) as measured.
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
    received_ns: StampNs | None = None
    state_seq: Seq | None = None
    measured_ns: StampNs | None = None
    position_steps: Steps8 | None = None
    velocity_mm_s: Velocity8 | None = None
    moving: bool = False
    decelerating: bool = False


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
    DEADMAN = "deadman"  # the commanding client's heartbeat is older than deadman_s, or its token went away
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


# The largest encoding of one setpoint (the longest float text msgspec writes, in every field), and from
# it the largest request: a payload above this is refused `too_large` before it is decoded at all.
_LONGEST = -1.2345678901234567e-300
MAX_SETPOINT_BYTES = len(encode(Setpoint(t_s=0.0, cable_mm=[_LONGEST] * 8, alpha_rad=[_LONGEST] * 4))) + 24
MAX_REQUEST_BYTES = 4_096 + MAX_TRAJECTORY_POINTS * (MAX_SETPOINT_BYTES + 1)
