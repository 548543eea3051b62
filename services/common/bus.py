"""A service node whose callbacks only enqueue, requests with typed replies, liveliness, publisher options."""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import msgspec
import zenoh

from services.interfaces import topics

from . import health
from .clock import Clock, WallClock
from .encoding import exact_only, json_encoding, send_error, send_reply, topic_encoding
from .keys import Keys
from .messages import CodecError, ErrorBody, ErrorReply, Reply, Request, Sequencer, decode, encode, peek_id

# Sessions live in .session; re-exported here, where every service and tool imports them from.
from .session import MAX_LEASE_MS, BusConfig, BusError, open_session, zenoh_config

__all__ = ["MAX_LEASE_MS", "BusConfig", "BusError", "Inbound", "Node", "RequestError", "RequestFailed",
           "matching", "open_session", "publisher_options", "request", "undeclare_all", "wait_alive", "zenoh_config"]

log = logging.getLogger(__name__)

def publisher_options(key: str, prefix: str) -> dict[str, Any]:
    """Zenoh publisher options of `key` from its delivery policy in the topic registry.

    A key the registry does not know is refused: every topic is declared once, in
    services/interfaces/topics.py, so the recorder, the monitor and the docs know it too.
    """
    suffix = key.removeprefix(prefix.rstrip("/") + "/")
    topic = topics.lookup(suffix)
    if topic is None or suffix == key:
        raise BusError(f"key {key!r} is not in the topic registry (services/interfaces/topics.py)")
    d = topic.delivery
    block = d in (topics.Delivery.BLOCK, topics.Delivery.URGENT_BLOCK)
    opts: dict[str, Any] = {
        "congestion_control": zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP}
    if d in (topics.Delivery.URGENT_BLOCK, topics.Delivery.URGENT_DROP):
        opts.update(priority=zenoh.Priority.REAL_TIME, express=True)
    opts["encoding"] = topic_encoding(topic)
    return opts


T = TypeVar("T")


@dataclass
class Inbound:
    """One thing a callback handed to the service thread."""

    tag: str
    item: Any


class Node:
    """A service's presence on the bus.

    Zenoh callbacks run on Zenoh's threads and must not do work (exceptions there are only printed),
    so every callback here only puts into `inbox`; the service thread takes from it. `close()` undeclares
    everything in reverse order and closes the session; use it as a context manager.
    """

    def __init__(self, name: str, bus: BusConfig, clock: Clock | None = None, inbox_size: int = 10_000,
                 settings: dict[str, str] | None = None) -> None:
        self.name = name
        self.keys = Keys(bus.prefix)
        self.clock = clock or WallClock()
        self.session = open_session(bus, name, wait=True, settings=settings)
        self.inbox: queue.Queue[Inbound] = queue.Queue(maxsize=inbox_size)
        self.dropped = 0
        self._declared: list[Any] = []
        self._seqs: dict[str, Sequencer] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._closed = False
        self._lock = threading.Lock()

    # --- declarations -------------------------------------------------------------------------------
    def announce(self) -> None:
        """Declare `<prefix>/alive/<name>`: done last, once the service is ready to serve."""
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive(self.name)))
        # A container's health check reads this (services/common/health.py); None outside containers.
        if (ready := health.announce(self.name, self.session)) is not None:
            self._declared.append(ready)

    def _enqueue(self, tag: str, item: Any) -> None:
        try:
            self.inbox.put_nowait(Inbound(tag, item))
        except queue.Full:
            # Never block a Zenoh thread; the loss is counted and logged by the service loop.
            self.dropped += 1

    def queryable(self, key: str, tag: str | None = None) -> None:
        t = tag or key
        self._declared.append(self.session.declare_queryable(key, exact_only(key, lambda q: self._enqueue(t, q))))

    def subscribe(self, key: str, tag: str | None = None) -> None:
        t = tag or key
        self._declared.append(self.session.declare_subscriber(key, lambda s: self._enqueue(t, s)))

    def watch_alive(self, key: str, tag: str = "alive") -> None:
        """Liveliness changes under `key` (PUT when a token appears, DELETE when it goes), with history."""
        self._declared.append(
            self.session.liveliness().declare_subscriber(key, lambda s: self._enqueue(tag, s), history=True)
        )

    def on_sample(self, key: str, callback: Callable[[zenoh.Sample], None]) -> None:
        """Raw callback for a hot path that must not wait behind the inbox (e.g. e-stop): keep it tiny."""
        self._declared.append(self.session.declare_subscriber(key, callback))

    # --- output -------------------------------------------------------------------------------------
    def seq(self, key: str) -> int:
        s = self._seqs.get(key)
        if s is None:
            s = self._seqs[key] = Sequencer()
        return s.next()

    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, **publisher_options(key, self.keys.prefix))
            self._publishers[key] = pub
            self._declared.append(pub)
        return pub

    def publisher(self, key: str) -> zenoh.Publisher:
        """The node's publisher of `key` (declared once), e.g. to ask whether anyone subscribes (matching)."""
        return self._publisher(key)

    def publish(self, key: str, msg: msgspec.Struct) -> None:
        self._publisher(key).put(encode(msg))

    def publish_raw(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self._publisher(key).put(payload, attachment=attachment)

    def reply(self, query: zenoh.Query, msg: msgspec.Struct) -> None:
        send_reply(query, msg)

    def reply_error(self, query: zenoh.Query, rid: str | None, code: str, message: str) -> None:
        log.warning("%s: request %s on %s rejected: %s: %s", self.name, rid, query.key_expr, code, message)
        err = ErrorReply(
            id=rid, error=ErrorBody(code=code, message=message[:1024]),
            stamp_ns=self.clock.now_ns(), seq=self.seq(f"{query.key_expr}#err"),
        )
        send_error(query, err)

    def serve(self, query: zenoh.Query, req_type: type[T], handler: Callable[[T], msgspec.Struct]) -> None:
        """Decode a request, run `handler`, reply; any failure becomes an error reply naming the problem."""
        try:
            self._serve(query, req_type, handler)
        finally:
            # The final reply goes out only when the query is dropped; holding it would stall the caller.
            query.drop()

    def _serve(self, query: zenoh.Query, req_type: type[T], handler: Callable[[T], msgspec.Struct]) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = decode(payload, req_type)
        except CodecError as exc:
            self.reply_error(query, peek_id(payload), exc.code, str(exc))
            return
        rid = getattr(req, "id", None)
        try:
            rep = handler(req)
        except RequestFailed as exc:
            self.reply_error(query, rid, exc.code, str(exc))
            return
        except Exception as exc:  # a bug must cost one request, never the service
            log.exception("%s: handler for %s failed", self.name, query.key_expr)
            self.reply_error(query, rid, "internal", f"{type(exc).__name__}: {exc}")
            return
        try:
            self.reply(query, rep)
        except CodecError as exc:
            log.error("%s: reply to %s is invalid: %s", self.name, rid, exc)
            self.reply_error(query, rid, exc.code, str(exc))

    # --- teardown -----------------------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        undeclare_all(self._declared)
        self._publishers.clear()
        try:
            self.session.close()
        except Exception as exc:
            log.debug("session close failed: %s", exc)

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def matching(pub: zenoh.Publisher) -> bool:
    """Whether any subscriber matches the publisher's key right now (through the router's ACL).

    zenoh-python 1.10 returns a MatchingStatus (its `.matching`) where its stubs say bool: both are read.
    """
    status: Any = pub.matching_status
    return bool(getattr(status, "matching", status))


def undeclare_all(entities: list[Any]) -> None:
    """Undeclare Zenoh entities newest first (a failure is logged, never stops the rest); empties the list."""
    for ent in reversed(entities):
        try:
            ent.undeclare()
        except Exception as exc:
            log.debug("undeclare failed: %s", exc)
    entities.clear()


class RequestFailed(Exception):
    """Raised by a handler to reject a request with a code and a message (becomes an ErrorReply)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


class RequestError(RuntimeError):
    """A client-side failed request: an error reply, no reply, or an undecodable reply."""

    def __init__(self, code: str, message: str, rid: str | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.rid = rid


def request(
    session: zenoh.Session, key: str, req: Request, reply_type: type[T], timeout_s: float = 2.0
) -> T:
    """Query `key` with `req` and return the decoded reply, or raise RequestError (never returns None)."""
    replies = session.get(key, payload=encode(req), encoding=json_encoding(type(req)), timeout=timeout_s,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for rep in replies:
        if rep.ok is not None:
            data = rep.ok.payload.to_bytes()
            try:
                out = decode(data, reply_type)
            except CodecError as exc:
                raise RequestError(exc.code, f"reply from {key}: {exc}", req.id) from exc
            rid = getattr(out, "id", None)
            if rid is not None and rid != req.id:
                raise RequestError("id_mismatch", f"reply id {rid!r} != request id {req.id!r}", req.id)
            return out
        err = rep.err
        assert err is not None
        try:
            e = decode(err.payload.to_bytes(), ErrorReply)
        except CodecError:
            raise RequestError("error", err.payload.to_string(), req.id) from None
        raise RequestError(e.error.code, e.error.message, e.id)
    raise RequestError("timeout", f"no reply from {key} within {timeout_s} s (is the service running?)", req.id)


def wait_alive(session: zenoh.Session, keys: list[str], timeout_s: float) -> list[str]:
    """Block until every liveliness key is present or the timeout passes; returns the missing ones."""
    missing = set(keys)
    cv = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        with cv:
            k = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                missing.discard(k)
            cv.notify_all()

    subs = [session.liveliness().declare_subscriber(k, on_token, history=True) for k in keys]
    try:
        with cv:
            cv.wait_for(lambda: not missing, timeout=timeout_s)
            return sorted(missing)
    finally:
        for s in subs:
            s.undeclare()


__all__ = [
    "BusConfig", "BusError", "Inbound", "Node", "Reply", "Request", "RequestError", "RequestFailed",
    "exact_only", "json_encoding", "open_session", "request", "send_error", "send_reply", "topic_encoding",
    "wait_alive", "zenoh_config",
]
