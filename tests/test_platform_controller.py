"""The platform's state machine in-process, on a scripted fake backend: the cases a real stage rarely shows."""

from __future__ import annotations

import pytest

from services.common.bus import RequestFailed
from services.common.clock import WallClock
from services.interfaces.platform import BaseCmd, BaseEventKind, BaseRequest, BaseSegment, BaseStatus, DoneReason
from services.platform.backends import Goto, Move, Path, Refused, StageBackend, StageCommand, StageReading, Stop
from services.platform.config import PlatformParams
from services.platform.controller import Controller


class FakeStage(StageBackend):
    """Moves only when told; `moving`, `fault` and `connected` are set by the test."""

    def __init__(self) -> None:
        self.r = StageReading(station="home", offset_mm=[0.0] * 3, velocity_mm_s=[0.0] * 3, moving=False)
        self.sent: list[object] = []
        self.stubborn = False  # ignores stops
        self.refuse: Refused | None = None
        self.clear_keeps: str | None = None

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def read_state(self) -> StageReading:
        return StageReading(**{**self.r.__dict__, "offset_mm": list(self.r.offset_mm)})

    def send_command(self, cmd: StageCommand) -> float:
        if isinstance(cmd, (Goto, Move, Path)):
            if self.refuse is not None:
                raise self.refuse  # refused by the controller: nothing started
            self.r.moving = True
        self.sent.append(cmd)
        if isinstance(cmd, (Goto, Move, Path)):
            return 2.0
        if isinstance(cmd, Stop) and not self.stubborn:
            self.r.moving = False
        return 0.0

    def estop(self) -> None:
        self.sent.append("estop")
        self.r.moving = False

    def enable(self) -> None:
        self.sent.append("enable")

    def disable(self) -> None:
        self.sent.append("disable")

    def clear_fault(self) -> None:
        self.sent.append("clear")
        self.r.fault = self.clear_keeps


class Rig:
    def __init__(self) -> None:
        self.now = 0.0
        self.b = FakeStage()
        self.c = Controller(PlatformParams(stop_timeout_s=0.5), self.b, WallClock(), "fake", lambda: self.now)
        self.n = 0

    def req(self, cmd: BaseCmd, **kw: object):
        self.n += 1
        r = BaseRequest(id=f"r{self.n}", stamp_ns=0, seq=0, cmd=cmd, client="task", **kw)  # type: ignore[arg-type]
        self.c.apply(r, r.id)
        return r.id

    def cycle(self, dt: float = 0.02) -> dict[str, object]:
        self.now += dt
        self.c.cycle()
        out, self.c.out = self.c.out, []
        return {tok: rep for tok, rep in out}


def test_motion_the_service_did_not_command_is_a_fault():
    g = Rig()
    g.req(BaseCmd.ENABLE)
    g.cycle()
    g.b.r.moving = True  # e.g. a goto whose reply was lost, or a controller bug
    g.cycle()
    assert g.c.status is BaseStatus.FAULT and "without a command" in (g.c.fault or "") and "estop" in g.b.sent
    with pytest.raises(RequestFailed) as ei:
        g.req(BaseCmd.GOTO, station="patient")
    assert ei.value.code == "fault"


def test_a_stage_that_does_not_stop_is_a_fault_and_the_stop_reply_says_so():
    g = Rig()
    g.req(BaseCmd.ENABLE)
    g.cycle()
    g.req(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 10.0], wait=True)
    g.cycle()
    g.b.stubborn = True
    stop = g.req(BaseCmd.STOP)
    assert g.cycle() == {}  # no reply while it still moves
    out = g.cycle(0.6)
    assert g.c.status is BaseStatus.FAULT and "did not stop" in (g.c.fault or "")
    assert out[stop].result == "stopped" and out[stop].status is BaseStatus.FAULT  # type: ignore[attr-defined]
    waited = out["r2"]
    assert waited.reason is DoneReason.FAULT and waited.result == "stopped"  # type: ignore[attr-defined]


def test_disable_ends_the_motion_and_clear_needs_the_cause_gone():
    g = Rig()
    g.req(BaseCmd.ENABLE)
    g.cycle()
    g.req(BaseCmd.GOTO, station="patient", wait=True)
    g.cycle()
    g.req(BaseCmd.DISABLE)
    out = g.cycle()
    assert out["r2"].reason is DoneReason.DISABLED and out["r3"].result == "disabled"  # type: ignore[attr-defined]
    assert g.c.status is BaseStatus.DISABLED
    g.b.r.fault = "stage controller fault DRV1: axis driver fault on axis y"
    g.cycle()
    assert g.c.status is BaseStatus.FAULT and [e.kind for e in g.c.events][-1] is BaseEventKind.FAULT
    g.b.clear_keeps = g.b.r.fault
    with pytest.raises(RequestFailed) as ei:
        g.c.clear_latch("by operator")  # the operator's clear (safety/clear)
    assert ei.value.code == "fault" and "persists" in str(ei.value) and g.c.status is BaseStatus.FAULT
    g.b.clear_keeps = None
    g.c.clear_latch("by operator")
    g.cycle()
    assert g.c.status is BaseStatus.DISABLED and g.c.events[-1].kind is BaseEventKind.CLEARED
    assert g.c.events[-1].detail == "by operator"


def test_refusals_start_nothing():
    g = Rig()
    g.req(BaseCmd.ENABLE)
    g.cycle()
    g.b.refuse = Refused("out_of_range", "beyond the travel")
    with pytest.raises(RequestFailed) as ei:
        g.req(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 10.0])
    assert ei.value.code == "out_of_range" and g.c.motion is None and g.c.status is BaseStatus.IDLE
    g.b.refuse = None
    g.b.r.connected = False
    g.cycle()
    with pytest.raises(RequestFailed) as ei:
        g.req(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 10.0])
    assert ei.value.code == "unreachable"
    g.b.r.connected = True
    g.cycle()
    with pytest.raises(RequestFailed) as ei:
        g.c.apply(BaseRequest(id="x", stamp_ns=0, seq=0, cmd=BaseCmd.MOVE, delta_mm=[0.0, 0.0, 1.0]), "x")
    assert ei.value.code == "no_client"
    assert not [s for s in g.b.sent if isinstance(s, (Goto, Move, Path))]


def test_a_path_is_checked_segment_by_segment_before_anything_is_sent():
    g = Rig()
    g.req(BaseCmd.ENABLE)
    g.cycle()

    def path(*segs: tuple[list[float], float], **kw: object) -> str:
        return g.req(BaseCmd.PATH, segments=[BaseSegment(delta_mm=d, speed_mm_s=v) for d, v in segs], **kw)

    for segs, code, text in (
        ((([0.0, 0.0, 5.0], 20.0), ([0.0, 0.0, 0.0005], 8.0)), "bad_request", "path segment 2"),
        ((([0.0, 0.0, 5.0], 20.0), ([0.0, 0.0, 5.0], 200.0)), "out_of_range", "path segment 2: speed 200"),
        ((([0.0, 0.0, 100.0], 0.2), ([0.0, 0.0, 1.0], 8.0)), "out_of_range", "max_motion_s"),
    ):
        with pytest.raises(RequestFailed) as ei:
            path(*segs)
        assert ei.value.code == code and text in str(ei.value), ei.value
    with pytest.raises(RequestFailed) as ei:
        path(([0.0, 0.0, 5.0], 20.0), station="home")
    assert ei.value.code == "bad_request" and "segments" in str(ei.value)
    with pytest.raises(RequestFailed) as ei:
        g.req(BaseCmd.PATH)
    assert ei.value.code == "bad_request"
    assert not [s for s in g.b.sent if isinstance(s, (Goto, Move, Path))] and g.c.status is BaseStatus.IDLE
    rid = path(([0.0, 0.0, 5.0], 20.0), ([1.0, 0.0, 2.0], 8.0), wait=True)
    assert g.b.sent[-1] == Path((((0.0, 0.0, 5.0), 20.0), ((1.0, 0.0, 2.0), 8.0)))
    assert g.c.status is BaseStatus.MOVING and g.c.motion is not None and g.c.motion.cmd is BaseCmd.PATH
    g.b.r.moving = False
    out = g.cycle()
    assert out[rid].result == "arrived" and out[rid].reason is DoneReason.COMPLETED
