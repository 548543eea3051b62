"""The actuators' side of the operator's clear (`<prefix>/safety/clear`): decode or refuse, release, outcome, reply."""

from __future__ import annotations

import json
import logging
import queue
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgspec
import zenoh

from services.common.bus import Node, RequestFailed
from services.common.encoding import json_encoding
from services.common.messages import CodecError, ErrorBody, ErrorReply, decode, encode, peek_id
from services.common.runtime import ThrottledLog
from services.interfaces.safety import MAX_CLEAR_BYTES, ClearLatch, ClearLatchReply, EStop

log = logging.getLogger(__name__)

# An asserted e-stop source repeats its sample at this period (`swab estop`: services/task/cli.py; a held
# button's bridge likewise); one sample alone latches, the repeats say the source is still held.
ESTOP_PERIOD_S = 0.02
# A clear is refused while the last e-stop sample arrived less than this ago: the source is still asserted.
# 25 periods: on the loaded test machine every path stalled for up to 0.22 s at once (tests/stack_util.py),
# so a held source is never taken for released; an operator who just let go waits half a second at most.
RELEASE_S = 25 * ESTOP_PERIOD_S

# The words of a refusal because the source is still held, and of a dry run's "a clear would be refused"
# (the operator's console finds them in the devices' answers: services/task/recover.py).
ASSERTED = "e-stop still asserted"
DRY_REFUSED = "dry run: a clear would be refused: "

# Who an e-stop's `source` is, for the operator (the role behind the name).
SOURCES = {"cli": "operator", "operator": "operator", "task": "task runner", "sim": "simulator",
           "monitor": "monitor"}


def estop_words(e: EStop) -> str:
    """Who sent an e-stop and why, in words: `cli (operator): "patient moved"` (the reason quoted as given)."""
    role = SOURCES.get(e.source)
    who = f"{e.source} ({role})" if role is not None and role != e.source else e.source
    return f"{who}: {json.dumps(e.reason, ensure_ascii=False)}" if e.reason else who


def estop_payload_words(payload: bytes) -> str:
    """`estop_words` of a raw e-stop sample; any sample on the key is an e-stop, even one that does not decode."""
    try:
        return estop_words(decode(payload, EStop))
    except CodecError:
        return "an undecodable e-stop message"


class ClearIntake:
    """Decodes `ClearLatch` queries on the service's command thread; a bad one is refused at once and clears
    nothing. Replies go out through `send`/`refuse`, each exactly once, and drop the query (its final)."""

    def __init__(self, node: Node, logger: logging.Logger = log) -> None:
        self.node = node
        self.log = logger
        self._refused = ThrottledLog(logger, "clear request refused", level=logging.WARNING)
        # The last e-stop sample's arrival (service clock): its own raw callback, one assignment, so the
        # release check sees every sample, whoever takes the latch (services/common/safety.py).
        self._estop_rx_ns: int | None = None
        node.on_sample(node.keys.safety_estop, self._on_estop)

    def _on_estop(self, _sample: zenoh.Sample) -> None:
        self._estop_rx_ns = self.node.clock.now_ns()

    def asserted(self) -> str | None:
        """Why a clear must be refused now because the e-stop source is still held (None: released)."""
        rx = self._estop_rx_ns
        if rx is None:
            return None
        age_s = max(0.0, (self.node.clock.now_ns() - rx) / 1e9)
        if age_s >= RELEASE_S:
            return None
        return f"{ASSERTED} (last sample {age_s * 1e3:.0f} ms ago): release it first"

    def take(self, query: zenoh.Query) -> ClearLatch | None:
        """The decoded request, or None once an error reply naming the problem was sent."""
        payload = query.payload
        size = len(payload) if payload is not None else 0
        if size > MAX_CLEAR_BYTES:
            self.refuse(query, None, "too_large", f"clear request of {size} bytes exceeds {MAX_CLEAR_BYTES} bytes; "
                        "it was not decoded and nothing was cleared")
            return None
        data = payload.to_bytes() if payload is not None else b""
        try:
            req = decode(data, ClearLatch)
        except CodecError as exc:
            self.refuse(query, peek_id(data), exc.code, f"{exc}; nothing was cleared")
            return None
        self.log.info("clear%s %s from %s: %s", " (dry run)" if req.dry_run else "", req.id, req.client,
                      req.reason or "(no reason given)")
        return req

    def refuse(self, query: zenoh.Query, rid: str | None, code: str, message: str) -> None:
        self._refused(f"{rid}: {code}: {message[:300]}")
        err = ErrorReply(id=rid, error=ErrorBody(code=code, message=message[:1024]), stamp_ns=self.node.clock.now_ns(),
                         seq=self.node.seq(f"{self.node.keys.safety_clear}#err"))
        try:
            query.reply_err(msgspec.json.encode(err), encoding=json_encoding(ErrorReply))
        finally:
            query.drop()

    def send(self, query: zenoh.Query, rep: ClearLatchReply) -> None:
        rep.seq = self.node.seq(self.node.keys.safety_clear)
        try:
            query.reply(query.key_expr, encode(rep), encoding=json_encoding(type(rep)))
        except CodecError as exc:  # a bug in building the reply: the client still gets an answer
            self.log.error("clear reply %s is invalid: %s", rep.id, exc)
            self.refuse(query, rep.id, "internal", str(exc))
            return
        except Exception as exc:
            self.log.error("clear reply %s failed: %s", rep.id, exc)
        query.drop()


def outcome(req: ClearLatch, before: str | None, after: str | None, error: str) -> dict[str, Any]:
    """`ok`, `cleared` and `message` of a reply, from the latch before and after the clear and the refusal.

    `after` is the latch the measured state shows (None: not latched): a clear refused by the device (a
    fault persists), or an e-stop taken in the same cycle as the clear, leaves the device latched. A dry
    run clears nothing: `ok` says whether a clear would be taken now (`error`: why not)."""
    if req.dry_run:
        if error:
            return {"ok": False, "cleared": False, "message": f"{DRY_REFUSED}{error}"[:1024]}
        would = "latched; a clear would release it" if before is not None else "nothing is latched"
        return {"ok": True, "cleared": False, "message": f"dry run: {would}; nothing was cleared"}
    if after is not None:
        why = error or f"latched again in the cycle of the clear ({after})"
        return {"ok": False, "cleared": False, "message": why[:1024]}
    if error:  # not latched, but the state could not be confirmed
        return {"ok": False, "cleared": False, "message": error[:1024]}
    if before is None:
        return {"ok": True, "cleared": False, "message": "nothing was latched"}
    return {"ok": True, "cleared": True, "message": f"cleared by {req.client}; holding, nothing moved"}


@dataclass
class Applied:
    """One clear the control thread took: its query, request, the latch before, and why it failed ("": it didn't)."""

    query: zenoh.Query
    req: ClearLatch
    before: str | None
    error: str = ""


class ClearQueue:
    """The clears between a device's command thread and its control thread (motors and stage alike).

    Command thread: `submit` decodes (a bad request is refused at once). Control thread: `apply` at the start
    of a cycle, before that cycle's e-stop is taken (an e-stop of the same cycle wins); the device then
    answers each `Applied` after the cycle, with that cycle's measured state. `close` refuses what the
    control loop never took.
    """

    def __init__(self, node: Node, device: str, logger: logging.Logger = log) -> None:
        self.device = device
        self.log = logger
        self.intake = ClearIntake(node, logger)
        self.handoff: queue.SimpleQueue[tuple[zenoh.Query, ClearLatch]] = queue.SimpleQueue()

    def submit(self, query: zenoh.Query) -> None:
        req = self.intake.take(query)
        if req is not None:
            self.handoff.put((query, req))

    def apply(self, latched: Callable[[], str | None], clear: Callable[[str], None]) -> list[Applied]:
        """Take every waiting clear: `latched()` is the latch in words (None: none), `clear(why)` clears it."""
        out: list[Applied] = []
        while True:
            try:
                query, req = self.handoff.get_nowait()
            except queue.Empty:
                return out
            a = Applied(query, req, latched())
            held = self.intake.asserted()
            if held is not None or req.dry_run:  # the source is still held (a clear would only latch again)
                a.error = held or ""
                out.append(a)
                continue
            try:
                clear(f"by {req.client}: {req.reason}" if req.reason else f"by {req.client}")
            except RequestFailed as exc:
                a.error = f"{exc.code}: {exc}"
            except Exception as exc:  # a backend failure costs this clear (the latch stays), never the loop
                self.log.exception("clear %s failed", req.id)
                a.error = f"internal: {type(exc).__name__}: {exc}"
            out.append(a)

    def close(self) -> None:
        while True:
            try:
                query, req = self.handoff.get_nowait()
            except queue.Empty:
                return
            self.intake.refuse(query, req.id, "stopping", f"the {self.device} service is stopping; nothing was cleared")
