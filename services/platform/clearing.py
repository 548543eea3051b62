"""The operator's clear (`<prefix>/safety/clear`) for the stage: applied at a cycle's start, answered after it."""

from __future__ import annotations

import logging
import queue
from dataclasses import dataclass

import zenoh

from services.common.bus import Node, RequestFailed
from services.common.latch import ClearIntake, outcome
from services.interfaces.platform import BaseState
from services.interfaces.safety import ClearLatch, ClearLatchReply

from .controller import LATCHED, Controller

log = logging.getLogger(__name__)


def latched(ctl: Controller) -> str | None:
    """The stage's latched e-stop or fault as a sentence (None: nothing is latched)."""
    return (ctl.fault or ctl.status.value) if ctl.status in LATCHED else None


@dataclass
class Applied:
    query: zenoh.Query
    req: ClearLatch
    before: str | None
    error: str = ""


class Clears:
    """Command thread: `submit` decodes (a bad request is refused at once). Control thread: `apply` at the
    start of a cycle, before that cycle's e-stop is taken (an e-stop of the same cycle wins), and `answer`
    once the cycle has read the stage, with that reading (the same as the cycle's base/state)."""

    def __init__(self, node: Node, ctl: Controller) -> None:
        self.ctl = ctl
        self.intake = ClearIntake(node, log)
        self.handoff: queue.SimpleQueue[tuple[zenoh.Query, ClearLatch]] = queue.SimpleQueue()

    def submit(self, query: zenoh.Query) -> None:
        req = self.intake.take(query)
        if req is not None:
            self.handoff.put((query, req))

    def apply(self) -> list[Applied]:
        out: list[Applied] = []
        while True:
            try:
                query, req = self.handoff.get_nowait()
            except queue.Empty:
                return out
            a = Applied(query, req, latched(self.ctl))
            held = self.intake.asserted()
            if held is not None or req.dry_run:  # the source is still held (a clear would only latch again)
                a.error = held or ""
                out.append(a)
                continue
            try:
                self.ctl.clear_latch(f"by {req.client}: {req.reason}" if req.reason else f"by {req.client}")
            except RequestFailed as exc:
                a.error = f"{exc.code}: {exc}"
            except Exception as exc:  # a backend failure costs this clear (the latch stays), never the loop
                log.exception("clear %s failed", req.id)
                a.error = f"internal: {type(exc).__name__}: {exc}"
            out.append(a)

    def answer(self, applied: list[Applied], state: BaseState) -> None:
        for a in applied:
            after = latched(self.ctl) if state.status in LATCHED else None
            self.intake.send(a.query, ClearLatchReply(
                id=a.req.id, stamp_ns=state.stamp_ns, seq=0, device="platform", status=state.status.value,
                latched_reason=a.before, measured_ns=state.stamp_ns, state_seq=state.seq, moving=state.moving,
                enabled=self.ctl.enabled, station=state.station, position_mm=list(state.offset_mm),
                velocity_mm_s=list(state.velocity_mm_s), **outcome(a.req, a.before, after, a.error),
            ))

    def close(self) -> None:
        """Refuse what the control loop never took."""
        while True:
            try:
                query, req = self.handoff.get_nowait()
            except queue.Empty:
                return
            self.intake.refuse(query, req.id, "shutdown", "the platform service is stopping; nothing was cleared")
