"""The operator's clear (`<prefix>/safety/clear`) for the motors: applied at a cycle's start, answered after it."""

from __future__ import annotations

import logging
from concurrent.futures import Executor

from services.common.bus import Node
from services.common.latch import Applied, ClearQueue, outcome
from services.interfaces.motors import MotorState, MotorStatus
from services.interfaces.safety import ClearLatchReply

from .controller import Controller

log = logging.getLogger(__name__)

LATCHED = (MotorStatus.ESTOP, MotorStatus.FAULT)


def latched(ctl: Controller) -> str | None:
    """The controller's latched e-stop or fault as a sentence (None: nothing is latched)."""
    if ctl.status is MotorStatus.ESTOP:
        return f"e-stop by {ctl.estop_source or 'an unknown source'}"
    if ctl.status is MotorStatus.FAULT:
        return f"fault: {ctl.fault}"
    return None


class Clears:
    """The motors' clears: the shared queue (services/common/latch.py ClearQueue), the controller's latch,
    and the answer after the cycle with its measured state; replies go out on the service's reply thread."""

    def __init__(self, node: Node, ctl: Controller, replier: Executor) -> None:
        self.ctl = ctl
        self.replier = replier
        self.queue = ClearQueue(node, "motors", log)
        self.intake = self.queue.intake
        self.submit = self.queue.submit  # command thread
        self.close = self.queue.close  # after the control loop has ended

    def apply(self) -> list[Applied]:
        """Control thread, at a cycle's start."""
        return self.queue.apply(lambda: latched(self.ctl), self.ctl.clear_latch)

    def answer(self, applied: list[Applied], state: MotorState) -> None:
        for a in applied:
            after = latched(self.ctl) if state.status in LATCHED else None
            rep = ClearLatchReply(
                id=a.req.id, stamp_ns=state.stamp_ns, seq=0, device="motors", status=state.status.value,
                latched_reason=a.before, measured_ns=state.stamp_ns, state_seq=state.seq,
                moving=any(m.velocity_mm_s != 0.0 for m in state.motors), enabled=state.enabled,
                position_mm=state.cable_mm(), velocity_mm_s=[m.velocity_mm_s for m in state.motors],
                **outcome(a.req, a.before, after, a.error),
            )
            try:
                self.replier.submit(self.intake.send, a.query, rep)
            except RuntimeError:  # the reply thread is gone: the service is stopping
                a.query.drop()
