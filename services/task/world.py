"""What the runner knows: the latest input of each kind, with its stamp, and the message clock."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from services.common.clock import SimClock
from services.interfaces.platform import BaseEvent, BaseState
from services.kinematics.messages import KinematicsState
from services.motors.messages import MotorEvent, MotorState

T = TypeVar("T")
HISTORY = 4096  # inputs of each kind kept, newest last (about 80 s at 50 Hz)
MAX_EVENTS = 256


def _hist() -> deque[Any]:
    return deque(maxlen=HISTORY)


def _events() -> deque[Any]:
    return deque(maxlen=MAX_EVENTS)


def first(items: Iterable[T], since_ns: int, until_ns: int | None, stamp: Callable[[T], int],
          pred: Callable[[T], bool] = lambda _x: True) -> T | None:
    """The earliest input stamped in [since_ns, until_ns] that satisfies `pred`.

    Decisions pick inputs by their stamps relative to a deterministic mark, never "the latest one when I
    looked": when it looked depends on arrival timing, which a replay does not reproduce.
    """
    for x in items:
        s = stamp(x)
        if s >= since_ns and (until_ns is None or s <= until_ns) and pred(x):
            return x
    return None


@dataclass
class World:
    """Inputs as received (stamps inside the window only). `clock` is the newest accepted `stamp_ns`:
    decisions use only it."""

    clock: SimClock = field(default_factory=SimClock)
    motors: MotorState | None = None
    kin: KinematicsState | None = None
    base: BaseState | None = None
    detections: dict[str, Any] = field(default_factory=dict)  # object id -> recent (frame, detection)
    suction: Any = None
    force: Any = None
    tool_status: Any = None
    motors_hist: deque[MotorState] = field(default_factory=_hist)
    kin_hist: deque[KinematicsState] = field(default_factory=_hist)
    base_hist: deque[BaseState] = field(default_factory=_hist)
    suction_hist: deque[Any] = field(default_factory=_hist)
    force_hist: deque[Any] = field(default_factory=_hist)
    motor_events: deque[MotorEvent] = field(default_factory=_events)
    base_events: deque[BaseEvent] = field(default_factory=_events)
    alive: set[str] = field(default_factory=set)
    estop: str | None = None
    paused: bool = False

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def stamp(self, stamp_ns: int) -> None:
        self.clock.set_ns(stamp_ns)

    def age_s(self, stamp_ns: int) -> float:
        return (self.now_ns() - stamp_ns) * 1e-9

    def done_event(self, cmd_id: str) -> MotorEvent | None:
        for ev in reversed(self.motor_events):
            if ev.cmd_id == cmd_id and ev.kind == "done":
                return ev
        return None
