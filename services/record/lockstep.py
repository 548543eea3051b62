"""Lockstep replay of a recorded run into a fresh task runner, to check that it decides exactly as before.

The recording holds the runner's inputs (motor and stage states and events, detections, suction, force, tool
status, e-stops, liveliness of the producing services, the operator's task commands) and its outputs (every
transition and every command it sent, with the replies it got, on `task/events`). The producers are absent
in a replay: the inputs are republished, the commands the runner sends to the motors, the base stage and the
suction cup are answered with the recorded replies, and the kinematics service runs live. The runner must use
the `sim` stamp window (`[task] clock = "sim"`): the recorded stamps are not this host's clock.

Order, not timing, carries the decisions: the replay delivers the inputs in recorded order and, at every
output the runner recorded, waits until the new runner has produced the same output (a barrier). A reply is
released at the point where the runner recorded receiving it. So the runner sees the same inputs before each
of its decisions at any replay speed, and `compare` checks its outputs against the recording.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import msgspec
import zenoh

from services.common.keys import Keys
from services.common.messages import decode, peek_id
from services.interfaces import topics
from services.interfaces.task import TaskEvent

from .reader import read_recording
from .replay import Replayer
from .result import ReadResult, RecordedMessage
from .schemas import LIVELINESS, QUERY, SAMPLE

log = logging.getLogger(__name__)

ABSENT = ("motors", "vision", "sim", "platform")  # producers whose tokens are replayed
# From the topic registry: the runner's inputs that an absent producer (or anyone: the e-stop) publishes,
# and the runner's queries that an absent producer serves (answered from the recording).
INPUTS = tuple(t.suffix for t in topics.TOPICS if t.kind is topics.Kind.SAMPLE and "task" in t.consumers
               and (t.publisher in ABSENT or t.publisher == "anyone"))
ANSWERED = tuple(t.suffix for t in topics.TOPICS if t.kind is topics.Kind.QUERY and "task" in t.consumers
                 and t.publisher in ABSENT)
LOOKAHEAD_NS = 500_000_000  # how far past an output the replay looks for the inputs that caused it


@dataclass
class LockstepResult:
    recorded: list[TaskEvent]
    replayed: list[TaskEvent]
    inputs: int = 0
    barriers: int = 0
    duration_s: float = 0.0
    mismatches: list[str] = field(default_factory=list)


class _Responder:
    """Holds the runner's queries to the absent producers; answers each with its recorded reply on cue.

    Replies are matched by request id: a query the recorded run abandoned (a move cut short by a stop)
    simply never gets one, as it did not then.
    """

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.pending: dict[str, zenoh.Query] = {}
        self.cv = threading.Condition()
        self._q = [session.declare_queryable(keys._k(k), self._on) for k in ANSWERED]

    def _on(self, q: zenoh.Query) -> None:
        rid = peek_id(q.payload.to_bytes() if q.payload is not None else b"")
        if rid is None:
            q.drop()
            return
        with self.cv:
            self.pending[rid] = q
            self.cv.notify_all()

    def answer(self, ev: TaskEvent, timeout_s: float) -> None:
        rid = peek_id(ev.reply.encode())
        with self.cv:
            if rid is None or not self.cv.wait_for(lambda: rid in self.pending, timeout_s):
                raise TimeoutError(f"the runner never sent request {rid} on {ev.key}, which the recording answers")
            q = self.pending.pop(rid)
        data = ev.reply.encode()
        if ev.trigger == "error":
            q.reply_err(data)
        else:
            q.reply(q.key_expr, data)
        q.drop()

    def close(self) -> None:
        with self.cv:
            for q in self.pending.values():
                q.drop()
            self.pending.clear()
        for queryable in self._q:
            queryable.undeclare()


def _strip(x: Any) -> Any:
    """A payload without its transport fields (stamps and sequence numbers differ between runs)."""
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in ("stamp_ns", "seq", "source_seq")}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _close(a: Any, b: Any, tol: float, path: str = "$") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        # A key on one side only counts as the same when its value is null: an optional field added to the type
        # since the recording (its default, None) changes nothing the runner decided.
        extra = a.keys() ^ b.keys()
        if any((a.get(k) if k in a else b.get(k)) is not None for k in extra):
            return f"{path}: keys {sorted(a)} != {sorted(b)}"
        for k in a.keys() & b.keys():
            if (d := _close(a[k], b[k], tol, f"{path}.{k}")) is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{path}: length {len(a)} != {len(b)}"
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            if (d := _close(u, v, tol, f"{path}[{i}]")) is not None:
                return d
        return None
    if isinstance(a, float | int) and isinstance(b, float | int) and not isinstance(a, bool):
        return None if abs(a - b) <= tol else f"{path}: {a!r} != {b!r}"
    return None if a == b else f"{path}: {a!r} != {b!r}"


def _json(text: str) -> Any:
    if not text:
        return None
    try:
        return msgspec.json.decode(text.encode())
    except msgspec.DecodeError:
        return text


def _fields(e: TaskEvent) -> tuple[Any, ...]:
    return (e.kind, e.dest, e.trigger, e.key, e.reason if e.kind != "command" else "")


def _segments(events: list[TaskEvent]) -> list[list[TaskEvent]]:
    """The events cut at every one that is not a command (transitions, notes): within a segment the step's
    branches run together (`ops.all_of`: arm and stage at once, with live kinematics replies), so what the
    runner decided is each key's own sequence there, not how the keys interleave."""
    out: list[list[TaskEvent]] = [[]]
    for e in events:
        if e.kind == "command":
            out[-1].append(e)
        else:
            out += [[e], []]
    return out


def _by_key(events: list[TaskEvent]) -> dict[str, list[tuple[int, TaskEvent]]]:
    keys: dict[str, list[tuple[int, TaskEvent]]] = {}
    for i, e in enumerate(events):
        keys.setdefault(e.key, []).append((i, e))
    return keys


def compare(recorded: list[TaskEvent], replayed: list[TaskEvent], tol: float = 1e-9) -> list[str]:
    """Every difference between two runs' outputs: kinds, transitions, notes in order; between them, each key's
    commands and replies in order with their payloads (keys may interleave differently: concurrent branches)."""
    out = []
    if len(recorded) != len(replayed):
        out.append(f"{len(recorded)} recorded events, {len(replayed)} replayed")
    at = 0
    for sa, sb in zip(_segments(recorded), _segments(replayed), strict=False):
        ka, kb = _by_key(sa), _by_key(sb)
        for key in sorted(set(ka) | set(kb)):
            la, lb = ka.get(key, []), kb.get(key, [])
            if len(la) != len(lb):
                out.append(f"events {at}-{at + len(sa)}: {len(la)} recorded on {key!r}, {len(lb)} replayed")
            for (i, a), (_, b) in zip(la, lb, strict=False):
                if _fields(a) != _fields(b):
                    out.append(f"event {at + i}: {_fields(a)} != {_fields(b)}")
                    continue
                for part in ("request", "reply"):
                    d = _close(_strip(_json(getattr(a, part))), _strip(_json(getattr(b, part))), tol, part)
                    if d is not None:
                        out.append(f"event {at + i} ({a.kind} {a.trigger} {a.key}): {d}")
        at += len(sa)
    return out


class Lockstep:
    """Replay `source` into the runner reachable through `session`; see the module docstring."""

    def __init__(self, source: str | ReadResult, session: zenoh.Session, *, speed: float = 1.0,
                 fast: bool = False, barrier_timeout_s: float = 20.0) -> None:
        self.result = source if isinstance(source, ReadResult) else read_recording(source)
        self.session = session
        self.keys = Keys(self.result.prefix or "swab")
        self.speed, self.fast, self.timeout = speed, fast, barrier_timeout_s
        self.replayed: list[TaskEvent] = []
        self._cv = threading.Condition()
        self.replayer = Replayer(self.result, session, liveliness=True, queries=True)

    def _wanted(self, m: RecordedMessage) -> bool:
        suffix = m.topic.split("/", 1)[1] if "/" in m.topic else m.topic
        if m.kind == SAMPLE:
            return suffix in INPUTS
        if m.kind == QUERY:
            return suffix == "task/cmd"
        if m.kind == LIVELINESS:
            return any(f'alive/{s}"' in m.data.decode(errors="replace") for s in ABSENT)
        return False

    def _on_event(self, s: zenoh.Sample) -> None:
        ev = decode(s.payload.to_bytes(), TaskEvent)
        with self._cv:
            self.replayed.append(ev)
            self._cv.notify_all()

    def run(self) -> LockstepResult:
        res = LockstepResult(recorded=[], replayed=self.replayed)
        sub = self.session.declare_subscriber(self.keys.task_events, self._on_event)
        responder = _Responder(self.session, self.keys)
        t0, base = time.perf_counter(), None
        msgs = [m for m in self.result.messages
                if (m.kind == SAMPLE and m.topic == self.keys.task_events) or self._wanted(m)]
        sent = [False] * len(msgs)
        try:
            self.replayer.wait_matching(5.0)
            for i, m in enumerate(msgs):
                if sent[i]:
                    continue
                if not self.fast:
                    base = m.log_time if base is None else base
                    due = t0 + (m.log_time - base) * 1e-9 / self.speed
                    if (wait := due - time.perf_counter()) > 0:
                        time.sleep(wait)  # replay pacing (scaled recorded time), not synchronisation
                if m.topic != self.keys.task_events:
                    self.replayer.send(m)
                    sent[i] = True
                    res.inputs += 1
                    continue
                ev = decode(m.data, TaskEvent)
                # The recorder may receive an output before the input that caused it (two paths, two
                # latencies). The event's stamp is the runner's clock when it decided: every input stamped
                # up to it, recorded shortly after, goes out before the barrier.
                for j in range(i + 1, len(msgs)):
                    n_ = msgs[j]
                    if n_.log_time > m.log_time + LOOKAHEAD_NS:
                        break
                    if (not sent[j] and n_.kind == SAMPLE and n_.topic != self.keys.task_events
                            and n_.publish_time <= ev.stamp_ns):
                        self.replayer.send(n_)
                        sent[j] = True
                        res.inputs += 1
                res.recorded.append(ev)
                suffix = ev.key.split("/", 1)[1] if "/" in ev.key else ev.key
                if ev.kind == "command" and ev.trigger in ("reply", "error") and suffix in ANSWERED:
                    responder.answer(ev, self.timeout)
                n = len(res.recorded)

                def produced(n: int = n) -> bool:
                    return len(self.replayed) >= n

                with self._cv:
                    if not self._cv.wait_for(produced, self.timeout):
                        res.mismatches.append(f"barrier {n}: the runner did not produce event {n} "
                                              f"({ev.kind} {ev.trigger} {ev.key} {ev.dest})")
                        break
                res.barriers += 1
        finally:
            responder.close()
            sub.undeclare()
            self.replayer.close()
        res.duration_s = time.perf_counter() - t0
        res.mismatches += compare(res.recorded, self.replayed)
        return res
