"""The base stage (mobile platform) as a device: `<prefix>/base/cmd` requests, `base/state`, `base/events`.

The paper mounts the robot on an omnidirectional mobile platform. The platform service (services/platform)
owns it through a backend (the simulator's stage over a link, or a serial stage controller) and serves this
interface; the task runner uses it to move between stations and for translations along the robot's base
axes (docs/station.md, docs/platform.md).

Life cycle: the stage starts `disabled` and never moves on its own. `enable` makes it `idle`; `goto` and
`move` and `path` (from a live `client`, whose heartbeat the stage's deadman follows) make it `moving`; the motion
ends `completed`, or by `stop`, e-stop (latched: `estop`), deadman (the client went silent), a fault
(latched: `fault`) or `disable`. The operator's clear (`<prefix>/safety/clear`, services/interfaces/safety.py,
not a command of this API) leaves `estop`/`fault` for `idle` (or `disabled`); the stage then holds where it
is and never resumes the interrupted motion.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

import msgspec

from services.common.messages import Message, Name, Reply, Request, RequestId, Seconds, ShortText, StampNs, Vec3Mm


class BaseCmd(StrEnum):
    ENABLE = "enable"  # disabled -> idle (holds where it is)
    DISABLE = "disable"  # ends any motion (reason `disabled`), de-energises; fault/estop stay latched
    GOTO = "goto"  # drive to a named station's nominal pose
    MOVE = "move"  # relative move along the robot base axes (fine positioning, insertions)
    # Consecutive relative moves in one motion: where the path goes straight on, the stage passes the
    # junction without stopping, at most at the lower of the two segments' speeds; a corner is an exact
    # stop; a segment's speed is never exceeded inside it (docs/platform.md "Paths"). Replied and ended as
    # a move: `arrived` at the last segment's end. Serial controllers refuse it (`unsupported`).
    PATH = "path"
    # Follow per-cycle setpoints on `<prefix>/base/servo` (BaseServo, from the same client, naming this
    # request's id) until `stop`, the e-stop, a fault or a deadman: the client's heartbeat, or no setpoint
    # for [platform] servo_timeout_s (then the stage's quick stop). Replied `accepted` at once; the
    # setpoints stay within `travel_mm` of where the servo started and within `speed_mm_s` (both capped by
    # the config); base/state reports the setpoint applied after those limits (docs/platform.md "Servo").
    SERVO = "servo"
    STOP = "stop"  # controlled stop, then hold; replied once applied, with the measured state
    STATUS = "status"


class BaseStatus(StrEnum):
    DISABLED = "disabled"
    IDLE = "idle"
    MOVING = "moving"
    FAULT = "fault"
    ESTOP = "estop"


class DoneReason(StrEnum):
    COMPLETED = "completed"
    STOPPED = "stopped"  # a stop command
    ESTOP = "estop"
    DEADMAN = "deadman"  # the commanding client's heartbeat or liveliness token went away
    FAULT = "fault"
    DISABLED = "disabled"


class BaseEventKind(StrEnum):
    DONE = "done"  # a motion ended; `reason` says how
    FAULT = "fault"
    ESTOP = "estop"
    CLEARED = "cleared"
    ENABLED = "enabled"
    DISABLED = "disabled"


# A sane minimum speed: a move's duration stays bounded (travel / speed), and 0 never divides anything.
SpeedMmS = Annotated[float, msgspec.Meta(ge=0.1, le=500.0)]
VelocityMmS = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]
Velocity3 = Annotated[list[VelocityMmS], msgspec.Meta(min_length=3, max_length=3)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
MAX_SEGMENTS = 16
MIN_SEGMENT_MM = 1e-3  # the stage's resolution (1 um): a shorter path segment is refused (`bad_request`)


class BaseSegment(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One segment of a `path`: a straight relative move and the speed cap inside it."""

    delta_mm: Vec3Mm  # robot base axes, from the previous segment's end (the first: from where the stage is)
    speed_mm_s: SpeedMmS  # the path speed cap inside this segment (refused above max_move_speed_mm_s)


Segments = Annotated[list[BaseSegment], msgspec.Meta(min_length=1, max_length=MAX_SEGMENTS)]


class BaseRequest(Request, kw_only=True):
    cmd: BaseCmd
    # The commanding client: required for goto/move/path (rejected `no_client` without a live token
    # `<prefix>/alive/<client>`); the deadman stops its motion when its heartbeat stops.
    client: Name | None = None
    station: Name | None = None  # goto
    delta_mm: Vec3Mm | None = None  # move, in the current robot base frame
    speed_mm_s: SpeedMmS | None = None  # move; default from the config
    segments: Segments | None = None  # path: 1..16 segments, each at least 0.001 mm long
    # servo: every setpoint is held within this box (half-width per axis, mm) around the start offset
    travel_mm: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] | None = None
    wait: bool = False  # goto/move/path: reply only once the motion has ended (result arrived or stopped)


# accepted: a motion started (no wait); arrived: a waited motion completed; stopped: the stop command's
# reply, or a waited motion that ended otherwise (see `reason`); status/enabled/disabled: those.
BaseResult = Literal["accepted", "arrived", "stopped", "status", "enabled", "disabled"]


class BaseReply(Reply, kw_only=True):
    """The applied command and the stage's measured state (stamp_ns: when it was measured)."""

    result: BaseResult
    status: BaseStatus
    station: Name
    offset_mm: Vec3Mm  # from the station's nominal pose, along the robot base axes
    velocity_mm_s: Velocity3  # measured, along the robot base axes
    moving: bool
    duration_s: Seconds  # of the accepted motion (0 for the others)
    reason: DoneReason | None = None  # how a waited motion ended
    fault: ShortText | None = None  # the latched fault or e-stop source


class BaseState(Message, kw_only=True):
    """`<prefix>/base/state`: every control cycle's while moving, stopping or changing, `idle_state_hz` at rest;
    stamped when the backend was read. `rate_hz` is the control rate while moving."""

    status: BaseStatus
    station: Name
    offset_mm: Vec3Mm
    velocity_mm_s: Velocity3
    moving: bool
    active_cmd_id: RequestId | None = None
    active_client: Name | None = None
    fault: ShortText | None = None
    estop_ns: StampNs | None = None  # when the latched e-stop was received (service clock)
    backend: Name = "sim"
    connected: bool = True  # the backend reaches its controller
    rate_hz: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)] = 50.0
    overruns: Count = 0
    # While a servo motion runs: the setpoint the controller got this cycle, after the travel box and the
    # speed limit (what the stage really follows), the `seq` of the BaseServo it came from, and whether
    # a limit changed it.
    servo_target_mm: Vec3Mm | None = None
    servo_seq: Count | None = None
    servo_limited: bool = False


class BaseServo(Message, kw_only=True):
    """`<prefix>/base/servo`: one setpoint of a running `servo` motion, latest wins (one per client cycle).

    It counts only while the servo motion `cmd_id` of `client` runs (otherwise it is dropped and counted);
    `target_mm` is the stage offset from the station's nominal pose (the same frame as `offset_mm`),
    `velocity_mm_s` the client's feed-forward velocity at that target."""

    cmd_id: RequestId
    client: Name
    target_mm: Vec3Mm
    velocity_mm_s: Velocity3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])


class BaseEvent(Message, kw_only=True):
    """`<prefix>/base/events`: motion ends (with reason), faults, e-stops, clears, enable/disable."""

    kind: BaseEventKind
    station: Name
    offset_mm: Vec3Mm
    cmd_id: RequestId | None = None
    cmd: BaseCmd | None = None
    client: Name | None = None
    reason: DoneReason | None = None
    detail: ShortText = ""
