"""In-process fakes for driving the task runner without Zenoh: a node, samples, replies, a responder."""

from __future__ import annotations

import queue
from dataclasses import dataclass, field
from typing import Any

import msgspec
import zenoh

from services.common.bus import Inbound
from services.common.clock import SimClock
from services.common.keys import Keys
from services.common.messages import ErrorBody, ErrorReply, decode, encode


class FakeBytes:
    def __init__(self, data: bytes) -> None:
        self._d = data

    def to_bytes(self) -> bytes:
        return self._d

    def to_string(self) -> str:
        return self._d.decode()


class FakeSample:
    def __init__(self, key_expr: str, payload: FakeBytes, kind: zenoh.SampleKind = zenoh.SampleKind.PUT) -> None:
        self.key_expr, self.payload, self.kind = key_expr, payload, kind


def sample(key: str, msg: msgspec.Struct | bytes) -> FakeSample:
    data = msg if isinstance(msg, bytes) else encode(msg)
    return FakeSample(key, FakeBytes(data))


def token(key: str, present: bool = True) -> FakeSample:
    return FakeSample(key, FakeBytes(b""), zenoh.SampleKind.PUT if present else zenoh.SampleKind.DELETE)


@dataclass
class _Ok:
    payload: FakeBytes


@dataclass
class FakeReply:
    ok: _Ok | None = None
    err: _Ok | None = None


def ok_reply(msg: msgspec.Struct) -> FakeReply:
    return FakeReply(ok=_Ok(FakeBytes(encode(msg))))


def err_reply(rid: str, code: str, message: str) -> FakeReply:
    e = ErrorReply(id=rid, error=ErrorBody(code=code, message=message))
    return FakeReply(err=_Ok(FakeBytes(msgspec.json.encode(e))))


class FakeNode:
    """Just what the runner uses of a Node: keys, clock, inbox, publish, seq, serve."""

    def __init__(self, prefix: str = "swab") -> None:
        self.keys = Keys(prefix)
        self.clock = SimClock()
        self.inbox: queue.Queue[Any] = queue.Queue()
        self.published: list[tuple[str, msgspec.Struct]] = []
        self._seq: dict[str, int] = {}
        self.connected = True  # the session has a router

    def seq(self, key: str) -> int:
        self._seq[key] = self._seq.get(key, -1) + 1
        return self._seq[key]

    def publish(self, key: str, msg: msgspec.Struct) -> None:
        self.published.append((key, msg))

    def _enqueue(self, tag: str, item: Any) -> None:
        self.inbox.put(Inbound(tag, item))

    def queryable(self, *_a: Any) -> None: ...
    def subscribe(self, *_a: Any) -> None: ...
    def watch_alive(self, *_a: Any) -> None: ...


@dataclass
class SentQuery:
    key: str
    payload: bytes
    on_reply: Any
    on_end: Any

    def msg(self, typ: Any) -> Any:
        return decode(self.payload, typ)

    @property
    def id(self) -> str:
        return str(msgspec.json.decode(self.payload)["id"])


@dataclass
class Transport:
    """Collects the runner's outgoing queries; the test answers them."""

    sent: list[SentQuery] = field(default_factory=list)

    def __call__(self, key: str, payload: bytes, on_reply: Any, on_end: Any, timeout_s: float) -> None:
        self.sent.append(SentQuery(key, payload, on_reply, on_end))
