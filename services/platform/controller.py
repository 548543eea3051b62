"""The base stage's state machine: checks requests, follows each motion to its end, latches faults and e-stops."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from services.common.bus import RequestFailed
from services.common.clock import Clock
from services.interfaces.platform import (
    BaseCmd,
    BaseEvent,
    BaseEventKind,
    BaseReply,
    BaseRequest,
    BaseResult,
    BaseState,
    BaseStatus,
    DoneReason,
)

from .backends import Refused, StageBackend, StageCommand, StageReading, Stop
from .config import PlatformParams
from .requests import motion_command
from .servo import ServoRun, SetpointSorter, start_run

log = logging.getLogger(__name__)
LATCHED = (BaseStatus.FAULT, BaseStatus.ESTOP)
# Reasons that end a motion at once; the others (stop, deadman, disable) end it when the stage is at rest.
AT_ONCE = (DoneReason.ESTOP, DoneReason.FAULT)
MOTION = (BaseCmd.GOTO, BaseCmd.MOVE, BaseCmd.PATH, BaseCmd.SERVO)
UNTIL_CLEARED = "held until the operator's clear (safety/clear: `swab rearm`)"


@dataclass
class Motion:
    cmd_id: str
    cmd: BaseCmd
    client: str
    duration: float
    reason: DoneReason | None = None  # why it is ending; None while it runs to completion
    detail: str = ""
    stop_deadline: float = math.inf
    waiters: list[tuple[Any, BaseRequest]] = field(default_factory=list)


@dataclass
class Parked:
    """A request answered at the end of this cycle (after the backend was read), or once at rest."""

    token: Any
    req: BaseRequest
    result: BaseResult
    duration: float = 0.0
    at_rest: bool = False


class Controller:
    """Owns status, motion and backend. Runs on the control thread only; replies collect in `out`."""

    def __init__(self, params: PlatformParams, backend: StageBackend, clock: Clock, backend_name: str,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.p = params
        self.backend = backend
        self.clock = clock
        self.backend_name = backend_name
        self._now = monotonic
        self.status = BaseStatus.DISABLED
        self.enabled = False
        self.fault: str | None = None  # the latched fault or e-stop source
        self.estop_ns: int | None = None
        self.motion: Motion | None = None
        self.reading: StageReading = backend.read_state()
        self.parked: list[Parked] = []
        self.out: list[tuple[Any, BaseReply]] = []
        self.events: list[BaseEvent] = []
        self.servo: ServoRun | None = None  # the running servo motion's setpoints and limits (servo.py)
        self.sorter = SetpointSorter()
        self._servo_sent = False  # this cycle's exchange already carried the servo's setpoint

    # --- requests -------------------------------------------------------------------------------
    def apply(self, req: BaseRequest, token: Any) -> None:
        """Accept (the reply follows at the end of this cycle, or when the motion ends) or raise RequestFailed."""
        cmd = req.cmd
        if cmd in MOTION:
            self._start(req, token)
        elif cmd is BaseCmd.STOP:
            self._halt(DoneReason.STOPPED, f"stop command {req.id}")
            self.parked.append(Parked(token, req, "stopped", at_rest=True))
        elif cmd is BaseCmd.ENABLE:
            self._require_unlatched()
            if not self.reading.connected:
                raise RequestFailed("unreachable", "the stage controller does not answer; nothing was enabled")
            if not self.enabled:
                self.backend.enable()
                self.enabled = True
                if self.status is BaseStatus.DISABLED:
                    self.status = BaseStatus.IDLE
                self._event(BaseEventKind.ENABLED, detail=f"by {req.client or '?'}")
                log.info("stage enabled (%s)", req.client or "?")
            self.parked.append(Parked(token, req, "enabled"))
        elif cmd is BaseCmd.DISABLE:
            self._halt(DoneReason.DISABLED, f"disable command {req.id}")
            self.backend.disable()
            if self.enabled:
                self.enabled = False
                self._event(BaseEventKind.DISABLED, detail=f"by {req.client or '?'}")
            if self.status is BaseStatus.IDLE:
                self.status = BaseStatus.DISABLED
            self.parked.append(Parked(token, req, "disabled", at_rest=True))
        else:
            self.parked.append(Parked(token, req, "status"))

    def _require_unlatched(self) -> None:
        if self.status is BaseStatus.ESTOP:
            raise RequestFailed("estop", f"e-stop latched ({self.fault}): {UNTIL_CLEARED}")
        if self.status is BaseStatus.FAULT:
            raise RequestFailed("fault", f"fault latched ({self.fault}): {UNTIL_CLEARED}")

    def _start(self, req: BaseRequest, token: Any) -> None:
        self._require_unlatched()
        if not self.enabled:
            raise RequestFailed("disabled", "the stage is disabled: send enable first")
        if self.motion is not None:
            raise RequestFailed("busy", f"{self.motion.cmd.value} {self.motion.cmd_id} is running: send stop first")
        if not self.reading.connected:
            raise RequestFailed("unreachable", "the stage controller does not answer")
        if self.reading.moving:
            raise RequestFailed("busy", "the stage is still moving (stopping): wait for rest")
        if req.client is None:
            raise RequestFailed("no_client", f"{req.cmd.value} needs the commanding client's name (`client`)")
        run = None
        if req.cmd is BaseCmd.SERVO:
            run = start_run(req, self.p, self.reading.offset_mm, self._now())
            command: StageCommand = run.command(self._now())  # hold where it is until the first setpoint
        else:
            command = motion_command(req, self.p)
        try:
            duration = self.backend.send_command(command)
        except Refused as exc:
            raise RequestFailed(exc.code, str(exc)) from None
        self.servo, self._servo_sent = run, run is not None
        self.motion = m = Motion(req.id, req.cmd, req.client, duration)
        self.status = BaseStatus.MOVING
        if req.wait:
            m.waiters.append((token, req))
        else:
            self.parked.append(Parked(token, req, "accepted", duration))
        log.info("%s %s from %s accepted: %.2f s", req.cmd.value, req.id, req.client, duration)

    def _halt(self, reason: DoneReason, detail: str) -> None:
        """Controlled stop (IEC 60204-1 cat. 2, then hold): command it now; the motion ends at rest."""
        m = self.motion
        if m is not None and (m.reason is None or reason in AT_ONCE):
            m.reason, m.detail = reason, detail
            m.stop_deadline = min(m.stop_deadline, self._now() + self.p.stop_timeout_s)
        try:
            self.backend.send_command(Stop())
        except Refused as exc:
            log.error("stop refused by the stage controller: %s", exc)

    def clear_latch(self, detail: str = "") -> None:
        """The operator's clear (safety/clear, clearing.py): estop/fault -> idle (or disabled), holding where it
        is; raises RequestFailed when the fault persists or the stage still moves (the latch stays)."""
        if self.status not in LATCHED:
            return
        self.backend.clear_fault()
        r = self.reading = self.backend.read_state()
        if r.fault:
            raise RequestFailed("fault", f"the fault persists: {r.fault}")
        if r.moving:
            raise RequestFailed("busy", "the stage is still moving: clear it once at rest")
        self.enabled = self.enabled and r.enabled
        self.status = BaseStatus.IDLE if self.enabled else BaseStatus.DISABLED
        self.fault = None
        self.estop_ns = None
        self._event(BaseEventKind.CLEARED, detail=detail)
        log.info("stage latch cleared (%s): %s, holding", detail or "?", self.status.value)

    # --- safety ---------------------------------------------------------------------------------
    def estop(self, rx_ns: int, source: str) -> None:
        if self.status is BaseStatus.ESTOP:
            return
        self.backend.estop()
        self.status = BaseStatus.ESTOP
        self.fault = f"e-stop by {source}"[:1000]
        self.estop_ns = rx_ns
        if self.motion is not None:
            self.motion.reason, self.motion.detail = DoneReason.ESTOP, self.fault
        self._event(BaseEventKind.ESTOP, detail=source)
        log.error("E-STOP latched (%s)", source)

    def set_fault(self, text: str) -> None:
        if self.status in LATCHED:
            return
        try:
            self.backend.estop()
        except Exception as exc:  # the fault may be the backend itself
            log.error("stopping after a fault failed: %s", exc)
        self.status = BaseStatus.FAULT
        self.fault = text[:1000]
        if self.motion is not None:
            self.motion.reason, self.motion.detail = DoneReason.FAULT, self.fault
        self._event(BaseEventKind.FAULT, detail=self.fault)
        log.error("FAULT: %s", text)

    def watch(self, check: Callable[[str], str | None]) -> None:
        """The deadman: stop the running motion when its client is gone or silent."""
        m = self.motion
        if m is None or m.reason is not None:
            return
        why = check(m.client)
        if why is not None:
            log.warning("deadman: %s %s stops: %s", m.cmd.value, m.cmd_id, why)
            self._halt(DoneReason.DEADMAN, why)

    def servo_cycle(self, setpoints: list[tuple[float, bytes]]) -> None:
        """Take the setpoints received since the last cycle, then drive a running servo: its setpoint deadman
        (no setpoint for servo_timeout_s: quick stop) or this cycle's limited setpoint, sent as the exchange."""
        m, run = self.motion, self.servo
        running = run if m is not None and m.cmd is BaseCmd.SERVO and m.reason is None else None
        self.sorter.sort(setpoints, running)
        sent, self._servo_sent = self._servo_sent, False
        if running is None or sent:
            return
        now = self._now()
        why = running.deadman(now)
        if why is not None:
            log.warning("servo %s stops: %s", running.cmd_id, why)
            self._halt(DoneReason.DEADMAN, why)
            return
        try:
            self.backend.send_command(running.command(now))
        except Refused as exc:  # the controller refused a setpoint inside our limits: stop, and say why
            self.set_fault(f"the stage controller refused the servo setpoint: {exc.code}: {exc}")

    # --- the cycle ------------------------------------------------------------------------------
    def cycle(self) -> None:
        """Read the backend, end the motion when it is over, check, and answer what waited for this read."""
        r = self.reading = self.backend.read_state()
        if r.fault and self.status not in LATCHED:
            self.set_fault(r.fault)
        elif self.enabled and not r.enabled and r.connected and self.status not in LATCHED:
            self.set_fault("the stage controller disabled itself")
        m = self.motion
        if m is None and r.moving and r.connected:
            if self.status in LATCHED:
                self.backend.estop()  # still moving after the stop at once: repeat it
            else:
                self.set_fault("the stage moves without a command")
        if m is not None:
            if m.reason is not None and m.reason not in AT_ONCE and r.moving and self._now() > m.stop_deadline:
                self.set_fault(f"the stage did not stop within stop_timeout_s {self.p.stop_timeout_s} s "
                               f"({m.reason.value}: {m.detail})")
            if m.reason in AT_ONCE or not r.moving:
                self._end(m)
        keep = []
        for pk in self.parked:
            if pk.at_rest and r.moving and self.status not in LATCHED:
                keep.append(pk)
            else:
                self.out.append((pk.token, self.reply(pk.req, pk.result, pk.duration)))
        self.parked = keep

    def _end(self, m: Motion) -> None:
        reason = m.reason or DoneReason.COMPLETED
        self.motion = None
        if m.cmd is BaseCmd.SERVO and self.servo is not None:
            m.detail = f"{m.detail}; servo: {self.servo.summary()}".lstrip("; ")
            self.servo = None
        if self.status is BaseStatus.MOVING:
            self.status = BaseStatus.IDLE if self.enabled else BaseStatus.DISABLED
        result: BaseResult = "arrived" if reason is DoneReason.COMPLETED else "stopped"
        for token, req in m.waiters:
            self.out.append((token, self.reply(req, result, m.duration, reason)))
        self._event(BaseEventKind.DONE, m, reason, m.detail)
        log.info("%s %s done: %s %s", m.cmd.value, m.cmd_id, reason.value, m.detail)

    # --- output ---------------------------------------------------------------------------------
    def _event(self, kind: BaseEventKind, m: Motion | None = None, reason: DoneReason | None = None,
               detail: str = "") -> None:
        r = self.reading
        self.events.append(BaseEvent(
            stamp_ns=self.clock.now_ns(), seq=0, kind=kind, station=r.station, offset_mm=_round(r.offset_mm),
            cmd_id=m.cmd_id if m else None, cmd=m.cmd if m else None, client=m.client if m else None,
            reason=reason, detail=detail[:1024],
        ))

    def reply(self, req: BaseRequest, result: BaseResult, duration: float = 0.0,
              reason: DoneReason | None = None) -> BaseReply:
        r = self.reading
        return BaseReply(
            id=req.id, stamp_ns=self.clock.now_ns(), seq=0, result=result, status=self.status, station=r.station,
            offset_mm=_round(r.offset_mm), velocity_mm_s=_round(r.velocity_mm_s), moving=r.moving,
            duration_s=min(max(duration, 0.0), 86_400.0), reason=reason, fault=self.fault,
        )

    def state(self, stamp_ns: int, seq: int, rate_hz: float, overruns: int) -> BaseState:
        r = self.reading
        m = self.motion
        run = self.servo if m is not None and m.cmd is BaseCmd.SERVO else None
        servo = {} if run is None else run.state_fields()
        return BaseState(
            stamp_ns=stamp_ns, seq=seq, status=self.status, station=r.station, offset_mm=_round(r.offset_mm),
            velocity_mm_s=_round(r.velocity_mm_s), moving=r.moving, active_cmd_id=m.cmd_id if m else None,
            active_client=m.client if m else None, fault=self.fault, estop_ns=self.estop_ns,
            backend=self.backend_name, connected=r.connected, rate_hz=rate_hz, overruns=overruns, **servo,
        )


def _round(v: list[float]) -> list[float]:
    return [round(float(x), 6) for x in v]
