"""The mobile platform (base stage) interface: `<prefix>/base/cmd` requests and replies.

The paper mounts the robot on an omnidirectional mobile platform. Here only the simulator serves this
interface (services/sim); a real platform's driver must serve the same queryable. The task runner uses it
to move between stations and for translations along the robot's base axes (docs/station.md).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

import msgspec

from services.common.messages import Name, Reply, Request, Seconds, Vec3Mm


class BaseCmd(StrEnum):
    GOTO = "goto"  # drive to a named station's nominal pose
    MOVE = "move"  # relative move along the robot base axes (fine positioning, insertions)
    STOP = "stop"
    STATUS = "status"


SpeedMmS = Annotated[float, msgspec.Meta(gt=0.0, le=500.0)]


class BaseRequest(Request, kw_only=True):
    cmd: BaseCmd
    station: Name | None = None  # goto
    delta_mm: Vec3Mm | None = None  # move, in the current robot base frame
    speed_mm_s: SpeedMmS | None = None  # move; default from the config
    wait: bool = False  # reply only once the stage has stopped


BaseResult = Literal["accepted", "arrived", "stopped", "status"]


class BaseReply(Reply, kw_only=True):
    result: BaseResult
    station: Name
    offset_mm: Vec3Mm  # from the station's nominal pose, along the robot base axes
    moving: bool
    duration_s: Seconds  # of the accepted motion (0 for stop/status)
