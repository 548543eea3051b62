"""The operator's clear (`<prefix>/safety/clear`) for the motors: applied at a cycle's start, answered after it."""

from __future__ import annotations

import logging
import queue
from concurrent.futures import Executor
from dataclasses import dataclass

import zenoh

from services.common.bus import Node, RequestFailed
from services.common.latch import ClearIntake, outcome
from services.interfaces.motors import MotorState, MotorStatus
from services.interfaces.safety import ClearLatch, ClearLatchReply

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


@dataclass
class Applied:
    query: zenoh.Query
    req: ClearLatch
    before: str | None
    error: str = ""


class Clears:
    """Command thread: `submit` decodes (a bad request is refused at once). Control thread: `apply` at the
    start of a cycle, before that cycle's e-stop is taken (an e-stop of the same cycle wins), and `answer`
    after the cycle with its measured state; replies go out on the service's reply thread."""

    def __init__(self, node: Node, ctl: Controller, replier: Executor) -> None:
        self.ctl = ctl
        self.replier = replier
        self.intake = ClearIntake(node, log)
        self.handoff: queue.SimpleQueue[tuple[zenoh.Query, ClearLatch]] = queue.SimpleQueue()

    # --- command thread ---------------------------------------------------------------------------
    def submit(self, query: zenoh.Query) -> None:
        req = self.intake.take(query)
        if req is not None:
            self.handoff.put((query, req))

    # --- control thread ---------------------------------------------------------------------------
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

    # --- shutdown ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Refuse what the control loop never took (after it has ended)."""
        while True:
            try:
                query, req = self.handoff.get_nowait()
            except queue.Empty:
                return
            self.intake.refuse(query, req.id, "stopping", "the motors service is stopping; nothing was cleared")
