"""Outgoing queries: send without waiting, route each reply (or the query's end) back as a step result."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from services.common.messages import CodecError, ErrorReply, decode, encode
from services.interfaces.task import TaskEventKind
from services.interfaces.task import TaskStateName as S

from .machine import MOTION_ALLOWED
from .ops import Publish, Query, StepFailed

log = logging.getLogger(__name__)

# (key, payload, on_reply, on_end, timeout_s): a Zenoh get that returns at once; tests replace it.
Transport = Callable[[str, bytes, Callable[[Any], None], Callable[[], None], float], None]
Note = Callable[..., None]
# A query that ends without a reply before this share of its timeout did not time out: nothing answered.
EARLY_END = 0.9


def zenoh_transport(session: zenoh.Session) -> Transport:
    def send(key: str, payload: bytes, on_reply: Callable[[Any], None], on_end: Callable[[], None],
             timeout_s: float) -> None:
        session.get(key, zenoh.handlers.Callback(on_reply, on_end), payload=payload, timeout=timeout_s,
                    consolidation=zenoh.ConsolidationMode.NONE)
    return send


@dataclass
class Pending:
    query: Query
    sent_s: float  # monotonic


class Outbox:
    """The step queries in flight, by request id. Replies come back through the runner's inbox."""

    def __init__(self, transport: Transport, enqueue: Callable[[str, Any], None], note: Note,
                 state: Callable[[], S], monotonic: Callable[[], float] = time.monotonic,
                 motion_log: Callable[[S, str], None] | None = None) -> None:
        self.transport = transport
        self._enqueue = enqueue
        self._note = note
        self._state = state
        self._now = monotonic
        self._motion_log = motion_log
        self.pending: dict[str, Pending] = {}
        self._replied: set[str] = set()

    def send(self, q: Query) -> None:
        rid = getattr(q.msg, "id")  # noqa: B009 - every request carries one
        st = self._state()
        if q.motion and st not in MOTION_ALLOWED:
            raise AssertionError(f"motion command in state {st.value}")
        payload = encode(q.msg)
        if q.motion and self._motion_log is not None:
            self._motion_log(st, type(q.msg).__name__)
        self.pending[rid] = Pending(q, self._now())
        log.debug("send %s %s on %s", rid, type(q.msg).__name__, q.key)
        enq = self._enqueue
        self.transport(q.key, payload, lambda r: enq("reply", (rid, r)), lambda: enq("reply_end", rid), q.timeout_s)
        self._note(TaskEventKind.COMMAND, key=q.key, trigger=type(q.msg).__name__, request=payload.decode())

    def publish(self, op: Publish, put: Callable[[str, Any], None]) -> None:
        """A step's sample (a servo setpoint): only in a state that may move, like a motion query."""
        if op.motion and self._state() not in MOTION_ALLOWED:
            raise AssertionError(f"motion setpoint on {op.key} in state {self._state().value}")
        put(op.key, op.msg)

    def clear(self) -> None:
        self.pending.clear()
        self._replied.clear()

    def on_reply(self, rid: str, reply: Any) -> tuple[Query, Any, StepFailed | None] | None:
        p = self.pending.pop(rid, None)
        if p is None:
            return None
        q = p.query
        self._replied.add(rid)
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            self._note(TaskEventKind.COMMAND, key=q.key, trigger="reply", reply=data.decode(errors="replace"))
            try:
                value: Any = decode(data, q.reply_type)
            except CodecError as exc:
                return q, None, StepFailed("bad_reply", f"{q.key}: {exc}")
            if getattr(value, "accepted", True) is False:
                return q, None, StepFailed("rejected", f"{q.key}: {getattr(value, 'reason', '')}")
            return q, value, None
        data = reply.err.payload.to_bytes()
        self._note(TaskEventKind.COMMAND, key=q.key, trigger="error", reply=data.decode(errors="replace"))
        try:
            err = decode(data, ErrorReply)
            return q, None, StepFailed(err.error.code, f"{q.key}: {err.error.message}")
        except CodecError:
            return q, None, StepFailed("error", f"{q.key}: {data[:200]!r}")

    def on_end(self, rid: str) -> tuple[Query, Any, StepFailed | None] | None:
        if rid in self._replied:
            self._replied.discard(rid)
            return None
        p = self.pending.pop(rid, None)
        if p is None:
            return None
        q, waited = p.query, self._now() - p.sent_s
        if waited >= EARLY_END * q.timeout_s:
            return q, None, StepFailed("timeout", f"no reply from {q.key} within {q.timeout_s:g} s", True)
        # Zenoh ends a query at once when nothing serves its key (the service is down, or the runner lost
        # its router): that is not a timeout, whatever the query's timeout was.
        return q, None, StepFailed("no_reply", f"the query to {q.key} ended after {waited * 1e3:.0f} ms with no "
                                               "reply: nothing serves it (service down or bus lost)")
