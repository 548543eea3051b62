"""The motors state machine: checks commands, runs profiles each cycle, detects faults (I/O only via the backend)."""

from __future__ import annotations

import logging

import numpy as np

from services.common.bus import RequestFailed
from services.common.clock import Clock
from services.common.deadman import Deadman
from services.common.messages import CodecError, encode
from services.interfaces.motors import (
    Disable,
    DoneReason,
    Enable,
    EventKind,
    Hold,
    Home,
    MotorCommand,
    MotorEvent,
    MotorReply,
    MotorState,
    MotorStatus,
    Move,
    Stop,
    Trajectory,
)

from . import report
from .backends import BackendState, MotorBackend
from .config import Axis, MotorsParams
from .planning import Motion, Planner, Prepared, Replan

log = logging.getLogger(__name__)
MOTION_CMDS = (Move, Trajectory)
UNTIL_CLEARED = "held until the operator's clear (safety/clear: `swab rearm`)"


class Controller:
    """Owns the status, the active motion and the backend; all methods but `prepare` run on the control thread."""

    def __init__(self, params: MotorsParams, axes: list[Axis], backend: MotorBackend, clock: Clock) -> None:
        self.p = params
        self.axes = axes
        self.backend = backend
        self.clock = clock
        self.period = 1.0 / params.rate_hz
        self.planner = Planner(params, axes)
        self.names = self.planner.names
        self.mps = self.planner.mps
        # Every start is disabled, whatever the drives report: motion needs an `enable` of this instance
        # (after a restart the controller may still be energised and holding: it stays so, refusing motion).
        self.status = MotorStatus.DISABLED
        self.armed = False  # `enable` received and no `disable` since: what a clear returns to
        self.fault: str | None = None
        self.estop_ns: int | None = None
        self.estop_source = ""  # who sent the latched e-stop (for the clear's reply)
        self.motion: Motion | None = None
        self.reading: BackendState = backend.read_state()
        self.hold: tuple[int, ...] = tuple(self.reading.position_steps)  # read by `prepare` on any thread
        self.setpoint: list[int] | None = None
        self.prev_setpoint: list[int] | None = None
        self.target_rounding = [0.0] * len(axes)
        self.events: list[MotorEvent] = []
        self.halts = 0  # motions cut by an e-stop, a fault or the deadman (the service cancels queued ones)
        self.client_heard_ns: int | None = None

    # --- helpers ----------------------------------------------------------------------------------
    def _event(
        self, kind: EventKind, motion: Motion | None = None, reason: DoneReason | None = None, detail: str = "",
    ) -> None:
        self.events.append(MotorEvent(
            stamp_ns=self.clock.now_ns(), seq=0, kind=kind, position_steps=list(self.reading.position_steps),
            cmd_id=motion.cmd_id if motion else None, cmd=motion.kind if motion else None, reason=reason,
            detail=detail,
        ))

    def _end_motion(self, reason: DoneReason, detail: str = "") -> None:
        m = self.motion
        if m is None:
            return
        self.motion = None
        self._event(EventKind.DONE, m, reason=reason, detail=detail or m.detail)
        log.info("%s %s done: %s %s", m.kind, m.cmd_id, reason.value, detail or m.detail)

    def _resync_hold(self, position: list[int]) -> None:
        self.hold = tuple(position)
        self.target_rounding = [0.0] * len(self.axes)
        self.setpoint = None
        self.prev_setpoint = None
        self.backend.resync()

    # --- commands ---------------------------------------------------------------------------------
    def prepare(self, cmd: MotorCommand) -> Prepared:
        """State-free checks and planning from the held position; safe on any thread."""
        return self.planner.prepare(cmd, self.hold)

    def _require(self, *, enabled: bool = True, idle: bool = True) -> None:
        if self.status is MotorStatus.ESTOP:
            raise RequestFailed("estop", f"e-stop latched ({self.estop_source or '?'}): {UNTIL_CLEARED}")
        if self.status is MotorStatus.FAULT:
            raise RequestFailed("fault", f"fault latched ({self.fault}): {UNTIL_CLEARED}")
        if enabled and self.status is MotorStatus.DISABLED:
            raise RequestFailed("disabled", "motors are disabled: send enable first")
        if idle and self.status is MotorStatus.MOVING and self.motion is not None:
            raise RequestFailed(
                "busy", f"{self.motion.kind} {self.motion.cmd_id} is running: send stop or hold first")
        if idle and self.status is MotorStatus.HOMING:
            raise RequestFailed("busy", "homing is running: send stop or hold first")

    def _reply(self, cmd: MotorCommand, **kw: object) -> MotorReply:
        kw.setdefault("status", self.status)
        return MotorReply(id=cmd.id, stamp_ns=self.clock.now_ns(), seq=0, cmd=type(cmd).__struct_config__.tag,  # type: ignore[arg-type]
                          **kw)  # type: ignore[arg-type]

    @property
    def decelerating(self) -> bool:
        m = self.motion
        return self.status is MotorStatus.MOVING and m is not None and m.reason is not DoneReason.COMPLETED

    def apply(self, prep: Prepared) -> MotorReply:
        """Accept or reject against the live state; an accepted motion starts in this very cycle.

        Raises Replan when the motors moved since `prep` was planned (planning again is the caller's job,
        off this thread: a long trajectory takes milliseconds to check).
        """
        cmd = prep.cmd
        if isinstance(cmd, MOTION_CMDS):
            self._require()
            if self.p.require_homing and not self.reading.homed:
                raise RequestFailed("not_homed", "motors are not homed: send home first")
            if prep.start != self.hold:
                raise Replan(f"{cmd.id}: planned from {prep.start}, the motors are at {self.hold}")
            assert prep.motion is not None
            tgt = prep.motion.target_steps
            mm = [a.mm_of(s) for a, s in zip(self.axes, tgt, strict=True)]
            rep = self._reply(cmd, status=MotorStatus.MOVING, target_steps=tgt, target_mm=mm,
                              rounding_mm=prep.rounding_mm, duration_s=prep.motion.duration)
            try:  # the reply must be sendable before anything starts: never a motion whose reply fails
                encode(rep)
            except CodecError as exc:
                raise RequestFailed("bad_request", f"{cmd.id}: {exc}") from exc
            self.motion = prep.motion
            self.status = MotorStatus.MOVING
            self.target_rounding = list(prep.rounding_mm)
            log.info("%s %s from %s accepted: %.3f s", prep.motion.kind, cmd.id, cmd.client, prep.motion.duration)
            return rep
        if isinstance(cmd, Enable):
            self._require(enabled=False, idle=False)
            self.armed = True
            if self.status is MotorStatus.DISABLED:
                self.backend.enable()
                self.reading = self.backend.read_state()
                self._resync_hold(self.reading.position_steps)
                self.status = MotorStatus.IDLE
        elif isinstance(cmd, Disable):
            self.armed = False
            self._end_motion(DoneReason.DISABLED, "disable command")
            self.backend.disable()
            if self.status not in (MotorStatus.ESTOP, MotorStatus.FAULT):
                self.status = MotorStatus.DISABLED
        elif isinstance(cmd, Home):
            self._require()
            self.backend.home()
            self.status = MotorStatus.HOMING
            n = len(self.axes)
            self.motion = Motion("home", cmd.id, cmd.client, lambda t: np.zeros(n), 0.0, [0] * n)
        elif isinstance(cmd, Hold):
            self._hold("hold command")
        elif isinstance(cmd, Stop):
            return self._stop(cmd)
        return self._reply(cmd)

    def _hold(self, why: str, reason: DoneReason = DoneReason.HELD) -> None:
        if self.status is MotorStatus.HOMING:
            self.backend.halt()
            self._end_motion(reason, why)
            self.status = MotorStatus.IDLE
            self.reading = self.backend.read_state()
            self._resync_hold(self.reading.position_steps)
        elif self.status is MotorStatus.MOVING:
            self.hold = tuple(self.setpoint) if self.setpoint is not None else self.hold
            self._end_motion(DoneReason.HELD, why)
            self.status = MotorStatus.IDLE

    def _stop(self, cmd: Stop) -> MotorReply:
        m = self.motion
        if self.status is not MotorStatus.MOVING or m is None or self.setpoint is None:
            self._hold("stop command")
            return self._reply(cmd)
        self._decelerate(DoneReason.STOPPED, "stop command")
        assert self.motion is not None
        return self._reply(cmd, target_steps=self.motion.target_steps, duration_s=self.motion.duration)

    def _decelerate(self, reason: DoneReason, detail: str) -> None:
        """Replace the active motion by a synchronised, jerk-limited ramp to rest from its current velocity."""
        m = self.motion
        assert m is not None
        if self.setpoint is None:
            self._hold(detail)
            return
        self.motion = self.planner.decel(m, self.setpoint, self.period, reason, detail)
        log.warning("%s %s: decelerating to rest in %.3f s (%s)", m.kind, m.cmd_id, self.motion.duration, detail)

    def clear_latch(self, detail: str = "") -> None:
        """The operator's clear (safety/clear, clearing.py): a latched fault or e-stop -> held or disabled;
        raises RequestFailed when the drives still report a fault (the latch stays)."""
        if self.status not in (MotorStatus.FAULT, MotorStatus.ESTOP):
            return
        self.backend.clear_fault()
        self.reading = self.backend.read_state()
        if self.reading.fault:
            raise RequestFailed("fault", f"the fault persists: {self.reading.fault}")
        # Back to held (IDLE) only if this instance was enabled and the drives still are; never moving.
        self.status = MotorStatus.IDLE if self.reading.enabled and self.armed else MotorStatus.DISABLED
        self.fault = None
        self.estop_ns = None
        self.estop_source = ""
        self._resync_hold(self.reading.position_steps)
        self._event(EventKind.CLEARED, detail=detail)
        log.info("motors latch cleared (%s): %s, holding", detail or "?", self.status.value)

    # --- safety -----------------------------------------------------------------------------------
    def estop(self, rx_ns: int, source: str = "") -> None:
        if self.status is MotorStatus.ESTOP:
            return
        self.backend.estop()
        self.status = MotorStatus.ESTOP
        self.estop_ns = rx_ns
        self.estop_source = source[:500]
        self.halts += 1
        self._end_motion(DoneReason.ESTOP, f"e-stop {source}".strip())
        self.reading = self.backend.read_state()
        self._resync_hold(self.reading.position_steps)
        self._event(EventKind.ESTOP, detail=source)
        log.error("E-STOP latched (%s)", source or "unknown source")

    def set_fault(self, text: str) -> None:
        if self.status in (MotorStatus.FAULT, MotorStatus.ESTOP):
            return
        try:
            self.backend.estop()
        except Exception as exc:  # the fault may be the backend itself
            log.error("stopping after a fault failed: %s", exc)
        self.status = MotorStatus.FAULT
        self.fault = text[:1000]
        self.halts += 1
        self._end_motion(DoneReason.FAULT, text[:1000])
        try:
            self.reading = self.backend.read_state()
        except Exception as exc:
            log.error("reading the motors after a fault failed: %s", exc)
        self._resync_hold(self.reading.position_steps)
        self._event(EventKind.FAULT, detail=text[:1000])
        log.error("FAULT: %s", text)

    def deadman(self, dm: Deadman, now_ns: int) -> None:
        """Stop the active motion (decelerate) or homing (halt) when its client is gone or silent."""
        m = self.motion
        self.client_heard_ns = None
        if self.status not in (MotorStatus.MOVING, MotorStatus.HOMING) or m is None or m.client is None:
            return
        age = dm.age_s(m.client)
        if age is not None:
            self.client_heard_ns = max(0, now_ns - round(age * 1e9))
        if m.reason is not DoneReason.COMPLETED:
            return  # already stopping
        why = dm.check(m.client)
        if why is None:
            return
        self.halts += 1
        if self.status is MotorStatus.HOMING:
            self._hold(why, DoneReason.DEADMAN)
        else:
            self._decelerate(DoneReason.DEADMAN, why)

    # --- the cycle --------------------------------------------------------------------------------
    def cycle(self, stamp_ns: int, seq: int, overruns: int = 0) -> MotorState:
        """Advance the active motion one period, command the backend, read it back, check, report."""
        self.advance()
        return self.state(stamp_ns, seq, overruns)

    def advance(self) -> None:
        """One period of `cycle` without its report (the service builds the state only when it is due)."""
        m = self.motion
        if m is not None and m.sent_final and self.status is MotorStatus.MOVING:
            self.hold = tuple(m.target_steps)
            self._end_motion(m.reason)
            self.status = MotorStatus.IDLE
        commanding = self.status in (MotorStatus.IDLE, MotorStatus.MOVING) and self.reading.enabled
        if commanding:
            target = self._next_target()
            self.prev_setpoint = self.setpoint
            self.setpoint = self.backend.send_command(target, self.period, self.reading.position_steps)
        self.reading = r = self.backend.read_state()
        if r.fault:
            self.set_fault(r.fault)
        elif commanding and not r.enabled:
            self.set_fault("the drives disabled themselves")
        elif commanding and self.prev_setpoint is not None:
            lag = report.following_fault(self, r)
            if lag:
                self.set_fault(lag)
        if self.status is MotorStatus.HOMING and r.homed and not r.homing:
            hm = self.motion
            self.motion = None
            self.status = MotorStatus.IDLE
            self._resync_hold(r.position_steps)
            self._event(EventKind.HOMED, hm)

    def _next_target(self) -> list[int]:
        m = self.motion
        if self.status is not MotorStatus.MOVING or m is None:
            return list(self.hold)
        m.t += self.period
        if m.t >= m.duration:
            m.sent_final = True
            return list(m.target_steps)
        x = np.asarray(m.sample(m.t), dtype=np.float64)
        if not np.isfinite(x).all():  # unreachable (every motion is checked before it starts): hold, no fault
            log.error("%s %s gave a non-finite setpoint at t=%.3f s: holding", m.kind, m.cmd_id, m.t)
            self._hold("non-finite setpoint", DoneReason.STOPPED)
            return list(self.hold)
        return [round(float(v)) for v in x]

    def state(self, stamp_ns: int, seq: int, overruns: int) -> MotorState:
        """What the motors report now (the cycle's state; also after a failed cycle)."""
        return report.motor_state(self, stamp_ns, seq, overruns)
