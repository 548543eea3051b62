"""What the runner knows: the latest input of each kind, with its stamp, and the message clock."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from services.common.clock import SimClock
from services.interfaces.kinematics import KinematicsState
from services.interfaces.motors import MotorEvent, MotorState
from services.interfaces.platform import BaseEvent, BaseState

HISTORY = 4096  # inputs of each kind kept at most, newest last (about 40 s at 100 Hz)
HISTORY_S = 5.0  # and only those stamped within this of the message clock, unless a run still needs them
MAX_EVENTS = 256


def _stamp_of(x: Any) -> int:
    return int(x.stamp_ns)


@dataclass(frozen=True, slots=True)
class KinAngles:
    """What the runner keeps of a kinematics state (validated whole on arrival): the steps read only its
    angles and stamp (moves.arm_at_rest, preflight). A decoded state is ~8 kB (its backbone points), this
    ~0.3 kB: at 100 Hz, held since a step's mark, that is most of the histories' memory."""

    stamp_ns: int
    seq: int
    alpha_rad: list[float]

    @classmethod
    def of(cls, m: KinematicsState) -> KinAngles:
        return cls(m.stamp_ns, m.seq, m.alpha_rad)


class History:
    """Inputs of one kind in arrival order, newest last, each with its arrival number (bounded).

    Bounded by count (`maxlen`) and by age: on each append, the oldest inputs stamped more than `keep_ns`
    before the message clock go, but never one stamped at or after `hold()` (the running run's mark): every
    wait scans only inputs stamped at or after the mark it starts from, the mark never moves back within a
    run, and a wait's scan looks at what is already kept in the same dispatch that starts it (StepEngine),
    so no wait can need an input this drops. At 100 Hz the age bound keeps 500 inputs instead of 4096.
    """

    def __init__(self, maxlen: int = HISTORY, keep_ns: int | None = None, now_ns: Callable[[], int] | None = None,
                 hold: Callable[[], int | None] = lambda: None, stamp: Callable[[Any], int] = _stamp_of) -> None:
        self._items: deque[tuple[int, Any]] = deque(maxlen=maxlen)
        self._n = 0
        self._keep_ns, self._now, self._hold, self._stamp = keep_ns, now_ns, hold, stamp

    def append(self, x: Any) -> None:
        self._n += 1
        self._items.append((self._n, x))
        if self._keep_ns is None or self._now is None:
            return
        floor = self._now() - self._keep_ns
        held = self._hold()
        if held is not None:
            floor = min(floor, held)
        items, stamp = self._items, self._stamp
        while len(items) > 1 and stamp(items[0][1]) < floor:
            items.popleft()

    def __iter__(self) -> Iterator[Any]:
        return (x for _, x in self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i: int) -> Any:
        return self._items[i][1]

    def after(self, n: int) -> list[tuple[int, Any]]:
        """The items that arrived after arrival number `n`, oldest first (only those are walked)."""
        out = []
        for item in reversed(self._items):
            if item[0] <= n:
                break
            out.append(item)
        out.reverse()
        return out


def _hist() -> History:
    return History()


def _events() -> deque[Any]:
    return deque(maxlen=MAX_EVENTS)


class Scan:
    """The earliest input of a history stamped in [since_ns, until_ns] that satisfies `pred`.

    Decisions pick inputs by their stamps relative to a deterministic mark, never "the latest one when I
    looked": when it looked depends on arrival timing, which a replay does not reproduce. A wait calls the
    scan on every input; each input is examined once (one that failed stays failed), so a long wait costs
    the same per input as a short one.
    """

    def __init__(self, since_ns: int, until_ns: int | None, stamp: Callable[[Any], int],
                 pred: Callable[[Any], bool] = lambda _x: True) -> None:
        self.since, self.until, self.stamp, self.pred = since_ns, until_ns, stamp, pred
        self._seen = 0

    def __call__(self, hist: History | None) -> Any:
        if hist is None:
            return None
        for n, x in hist.after(self._seen):
            self._seen = n
            s = self.stamp(x)
            if s >= self.since and (self.until is None or s <= self.until) and self.pred(x):
                return x
        return None


@dataclass
class World:
    """Inputs as received (stamps inside the window only). `clock` is the newest accepted `stamp_ns`:
    decisions use only it. The histories keep `history_s` of inputs, and all since `hold_ns` (see History)."""

    clock: SimClock = field(default_factory=SimClock)
    history_s: float = HISTORY_S
    hold_ns: int | None = None  # the running run's mark (the runner sets it; None between runs)
    motors: MotorState | None = None
    kin: KinAngles | None = None
    base: BaseState | None = None
    detections: dict[str, History] = field(default_factory=dict)  # object id -> recent (frame, detection)
    # On-demand input tag -> the first stamp its current subscription's waits count from: the frame stamp
    # of the first sample taken behind the subscription's fence (0: fence taken, no sample yet; inputs.OnDemand).
    feeds_from: dict[str, int] = field(default_factory=dict)
    suction: Any = None
    force: Any = None
    tool_status: Any = None
    motors_hist: History = field(default_factory=_hist)
    kin_hist: History = field(default_factory=_hist)
    base_hist: History = field(default_factory=_hist)
    suction_hist: History = field(default_factory=_hist)
    force_hist: History = field(default_factory=_hist)
    track_hist: History = field(default_factory=_hist)  # tool/track, every object (on demand: the force loop)
    motor_events: deque[MotorEvent] = field(default_factory=_events)
    base_events: deque[BaseEvent] = field(default_factory=_events)
    alive: set[str] = field(default_factory=set)
    estop: str | None = None
    paused: bool = False

    def __post_init__(self) -> None:
        for name in ("motors_hist", "kin_hist", "base_hist", "suction_hist", "force_hist", "track_hist"):
            setattr(self, name, self.history())

    def history(self, maxlen: int = HISTORY, stamp: Callable[[Any], int] = _stamp_of) -> History:
        """A history bounded by `history_s` of the message clock and by the running run's mark."""
        return History(maxlen, int(self.history_s * 1e9), self.now_ns, lambda: self.hold_ns, stamp)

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
