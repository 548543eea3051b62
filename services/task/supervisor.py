"""Safety supervision on every input: e-stop, arm and stage faults, lost services or bus, over-force.

A lost service is judged after a short grace (motion is stopped at once): when the runner's session has
no router, or every service's token vanished together, the cause is the bus, not the first service whose
token happened to be processed first.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from services.interfaces import motors as mm
from services.interfaces.platform import BaseStatus
from services.interfaces.task import TaskStateName as S

from .machine import ACTIVE, STEPPING
from .ops import StepFailed
from .procedure import ProcedureConfig
from .world import World

SELF = "task"
# Tokens that vanish within this of each other vanished "at once" (one router link going down drops them
# all within milliseconds; services dying on their own lose their tokens a lease, about 1 s, apart).
LOSS_GRACE_S = 0.1
# Without these the stage cannot withdraw the swab (or the arm cannot be trusted to hold still).
NEEDED_TO_WITHDRAW = ("motors", "platform")


@dataclass(frozen=True)
class Cause:
    """Why a run stopped. `kind`: estop, device, lost, bus, stop_unacked, over_force, step, bug, abort."""

    kind: str
    reason: str
    lost: tuple[str, ...] = ()
    stamp_ns: int | None = None  # of the input that showed it (None: no stamped input did)

    @property
    def auto_withdraw(self) -> bool:
        """May the runner withdraw the swab from the mouth on its own after this (devices permitting)?"""
        if self.kind in ("estop", "device", "bus", "stop_unacked", "withdraw_failed", "interrupted"):
            return False
        if self.kind == "lost":
            return not set(self.lost) & set(NEEDED_TO_WITHDRAW)
        return True


def devices_ready(w: World, need_stage: bool = True) -> str | None:
    """None when the arm and the stage are neither faulted nor latched (the stage can move); else why not."""
    if w.motors is not None and w.motors.status in (mm.MotorStatus.FAULT, mm.MotorStatus.ESTOP):
        return f"the motors are {w.motors.status.value} ({w.motors.fault or ''}): clear them first"
    if need_stage:
        if w.base is None:
            return "no stage state received"
        if w.base.status in (BaseStatus.FAULT, BaseStatus.ESTOP, BaseStatus.DISABLED):
            return f"the stage is {w.base.status.value} ({w.base.fault or ''}): clear it first"
        if "platform" not in w.alive:
            return "the platform service is not alive"
    return None


# StepFailed codes that mean a device latched (its reply, its done event or its rejection says so).
DEVICE_CAUSES = {"estop": "estop", "device_fault": "device", "fault": "device"}


def step_failure(st: S, f: StepFailed, error: str | None) -> tuple[Cause, S, str | None]:
    """What a failed step means: the cause, where the run goes (aborting or fault), the run's error."""
    if f.code in DEVICE_CAUSES:
        # The arm or the stage latched an e-stop or a fault: that is the cause, whatever step saw it.
        return Cause(DEVICE_CAUSES[f.code], f"{st.value}: {f}"), S.FAULT, error or f"{st.value}: {f}"
    if f.code == "over_force" and st in ACTIVE:
        # The force loop's retract (contact.py): the over-force path, as the supervisor's own (withdraw, re-arm).
        return Cause("over_force", f"{st.value}: {f.message}"), S.FAULT, error or f"{st.value}: {f}"
    if st == S.WITHDRAWING:
        return Cause("withdraw_failed", f"withdrawal failed, the swab may still be in the mouth: {f}"), S.FAULT, error
    if st == S.ABORTING:
        more = f"abort could not complete: {f}"
        return Cause("step", more), S.FAULT, f"{error}; {more}" if error else f"aborting: {f}"
    return Cause("step", str(f)), S.ABORTING, f"{st.value}: {f}"


def withdraw_refusal(cause: Cause | None, w: World, tried: int) -> str | None:
    """Why the runner may not withdraw the swab on its own after `cause` (None: it may)."""
    if tried:
        return "the automatic withdrawal was tried already"
    if cause is None or not cause.auto_withdraw:
        return f"not on its own after {cause.kind if cause else 'this fault'}"
    return devices_ready(w)


class Supervisor:
    def __init__(self, world: World, params: ProcedureConfig, connected: Callable[[], bool],
                 monotonic: Callable[[], float] = time.monotonic,
                 latches_handled: Callable[[], bool] = lambda: True) -> None:
        self.world, self.params, self._connected, self._now = world, params, connected, monotonic
        # Preflight handles the latches a run starts with itself (clears them after a re-arm, else one reason).
        self._latches_handled = latches_handled
        self.lost: set[str] = set()
        self._deadline: float | None = None

    def required(self, state: S) -> list[str]:
        need = list(self.params.required_services)
        if state == S.WITHDRAWING:
            return [s for s in need if s == "platform"]
        if (state in ACTIVE and state != S.PREFLIGHT) or state == S.ABORTING:
            return need
        return []  # preflight waits for the required services itself, with its own timeout

    def check(self, state: S) -> Cause | None:
        """A cause to stop now, from the newest inputs (None: carry on)."""
        if state not in STEPPING:
            return None
        w = self.world
        if w.estop is not None:
            return Cause("estop", f"e-stop by {w.estop}")
        if state == S.PREFLIGHT and not self._latches_handled():
            return None
        if w.motors is not None and w.motors.status in (mm.MotorStatus.FAULT, mm.MotorStatus.ESTOP):
            return Cause("device", f"motors {w.motors.status.value}: {w.motors.fault or ''}", (), w.motors.stamp_ns)
        if w.base is not None and w.base.status in (BaseStatus.FAULT, BaseStatus.ESTOP):
            return Cause("device", f"stage {w.base.status.value}: {w.base.fault or ''}", (), w.base.stamp_ns)
        limit = self.params.sample.force_limit_n
        if state == S.SAMPLE and w.force is not None and abs(w.force.force_n) > limit:
            return Cause("over_force", f"over-force {w.force.force_n:.2f} N > {limit:.2f} N in the throat", (),
                         w.force.stamp_ns)
        return None

    def missing(self, state: S) -> list[str]:
        """Required services without a token now; starts the grace when the first goes."""
        gone = [s for s in self.required(state) if s not in self.world.alive]
        if gone and self._deadline is None:
            self._deadline = self._now() + LOSS_GRACE_S
        self.lost |= set(gone)
        return gone

    @property
    def judging(self) -> bool:
        return self._deadline is not None

    def verdict(self) -> Cause | None:
        """After the grace: what was lost (the bus, or these services); None while still judging."""
        if self._deadline is None or self._now() < self._deadline:
            return None
        lost = tuple(sorted(self.lost))
        self._deadline, self.lost = None, set()
        if not self._connected():
            return Cause("bus", "lost the router: the task runner's session has no router, so every service is "
                                f"unreachable (tokens gone: {', '.join(lost)})", lost)
        others = self.world.alive - {SELF}
        if not others and len(lost) > 1:
            return Cause("bus", f"lost the bus: every service's liveliness token vanished at once ({', '.join(lost)})"
                                "; the router or the network is down", lost)
        return Cause("lost", f"required service lost: {', '.join(lost)}", lost)

    def reset(self) -> None:
        self._deadline, self.lost = None, set()
