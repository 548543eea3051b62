"""The simulated stage controller's link, `<prefix>/sim/stage/cmd`: the platform's `sim` backend is its host.

The world simulator (services/sim) plays the stage's motion controller. Its host, the platform service,
sends one request per control cycle: a command, or `status`, which is the keepalive. The controller side
of the deadman lives in the simulator: when no request arrives for `link_timeout_s` while the stage
moves, it stops on its own and latches the fault `link timeout` (motion refused until `clear`). So the
stage stops even when the platform service, or the router between them, is gone.
"""

from __future__ import annotations

from enum import StrEnum

from services.common.messages import Name, Reply, Request, Seconds, ShortText, StampNs, Vec3Mm

from .platform import Segments, SpeedMmS, Velocity3


class SimStageCmd(StrEnum):
    STATUS = "status"  # keepalive: the measured state
    GOTO = "goto"
    MOVE = "move"
    PATH = "path"  # blended relative segments (services/interfaces/platform.py BaseCmd.PATH)
    SERVO = "servo"  # follow `target_mm` (and `velocity_mm_s`) within `speed_mm_s`, until stop/estop/timeout
    STOP = "stop"  # stop and hold, not latched
    ESTOP = "estop"  # stop and hold, latched until `clear`
    CLEAR = "clear"  # clear the e-stop latch and the fault


class SimStageRequest(Request, kw_only=True):
    cmd: SimStageCmd
    station: Name | None = None  # goto
    delta_mm: Vec3Mm | None = None  # move, along the current robot base axes
    speed_mm_s: SpeedMmS | None = None  # move; default: the stage's move speed
    segments: Segments | None = None  # path, along the current robot base axes
    target_mm: Vec3Mm | None = None  # servo: the offset to follow (station frame, as offset_mm)
    velocity_mm_s: Velocity3 | None = None  # servo: feed-forward velocity at the target


class SimStageReply(Reply, kw_only=True):
    """The controller's state after applying the request. Refusals are error replies with a code:
    `unknown_station`, `out_of_range`, `busy`, `estop`, `fault`, `bad_request`."""

    station: Name
    offset_mm: Vec3Mm
    velocity_mm_s: Velocity3
    moving: bool
    duration_s: Seconds  # of the motion this request started (0 otherwise)
    estop: bool  # latched
    fault: ShortText | None = None  # latched, e.g. the link timeout
    link_timeout_s: Seconds
    boot_ns: StampNs  # when this controller started: a change means it restarted (the host must hold)
