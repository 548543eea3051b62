"""The operator's clear (`<prefix>/safety/clear`) for the stage: applied at a cycle's start, answered after it."""

from __future__ import annotations

import logging

from services.common.bus import Node
from services.common.latch import Applied, ClearQueue, outcome
from services.interfaces.platform import BaseState
from services.interfaces.safety import ClearLatchReply

from .controller import LATCHED, Controller

log = logging.getLogger(__name__)


def latched(ctl: Controller) -> str | None:
    """The stage's latched e-stop or fault as a sentence (None: nothing is latched)."""
    return (ctl.fault or ctl.status.value) if ctl.status in LATCHED else None


class Clears:
    """The stage's clears: the shared queue (services/common/latch.py ClearQueue), the controller's latch,
    and the answer once the cycle has read the stage, with that reading (the same as the cycle's base/state)."""

    def __init__(self, node: Node, ctl: Controller) -> None:
        self.ctl = ctl
        self.queue = ClearQueue(node, "platform", log)
        self.intake = self.queue.intake
        self.submit = self.queue.submit  # command thread
        self.close = self.queue.close  # after the control loop has ended

    def apply(self) -> list[Applied]:
        """Control thread, at a cycle's start."""
        return self.queue.apply(lambda: latched(self.ctl), self.ctl.clear_latch)

    def answer(self, applied: list[Applied], state: BaseState) -> None:
        for a in applied:
            after = latched(self.ctl) if state.status in LATCHED else None
            self.intake.send(a.query, ClearLatchReply(
                id=a.req.id, stamp_ns=state.stamp_ns, seq=0, device="platform", status=state.status.value,
                latched_reason=a.before, measured_ns=state.stamp_ns, state_seq=state.seq, moving=state.moving,
                enabled=self.ctl.enabled, station=state.station, position_mm=list(state.offset_mm),
                velocity_mm_s=list(state.velocity_mm_s), **outcome(a.req, a.before, after, a.error),
            ))
