"""Replay a recording onto the bus: original timing (scaled) or as fast as possible, dropping nothing."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh

from .reader import read_recording
from .result import ReadResult, RecordedMessage
from .schemas import LIVELINESS, QUERY, SAMPLE, LivelinessEvent

log = logging.getLogger(__name__)

SPIN_S = 0.0005  # the last half millisecond before a deadline is spun, not slept, for timing accuracy


@dataclass
class ReplayStats:
    """What a replay did, and how close to the recorded timing it was (lateness = actual - scheduled)."""

    published: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    tokens_declared: int = 0
    tokens_undeclared: int = 0
    queries: int = 0
    query_replies: int = 0
    query_errors: int = 0
    invalid_replayed: int = 0
    duration_s: float = 0.0
    lateness_ms: list[float] = field(default_factory=list, repr=False)

    def timing(self) -> dict[str, float]:
        if not self.lateness_ms:
            return {"mean_ms": 0.0, "p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
        s = sorted(self.lateness_ms)
        return {"mean_ms": sum(s) / len(s), "p50_ms": s[len(s) // 2], "p99_ms": s[min(len(s) - 1, int(len(s) * 0.99))],
                "max_ms": s[-1]}


def _expand(exprs: Iterable[str], prefix: str) -> list[zenoh.KeyExpr]:
    """Key filters: absolute (`swab/motors/**`) or relative to the recording's prefix (`motors/**`)."""
    out = []
    for e in exprs:
        e = e.strip().strip("/")
        if not e:
            continue
        full = e if e == prefix or e.startswith(prefix + "/") or e.startswith("**") else f"{prefix}/{e}"
        out.append(zenoh.KeyExpr(full))
    return out


def _set_when_matching(ev: threading.Event) -> Callable[[zenoh.MatchingStatus], None]:
    def cb(st: zenoh.MatchingStatus) -> None:
        if st.matching:
            ev.set()

    return cb


class Replayer:
    """Republish a recording's samples, liveliness tokens (declared / undeclared) and, opt-in, its queries.

    Order is the recorded (receive) order, globally. Timing follows the recorded `timebase` ("log": the
    recorder's receive times, one clock; "publish": the source stamps) divided by `speed`; `fast` drops the
    waits. Publishers are reliable with `CongestionControl.BLOCK`, so a slow link blocks the replay instead
    of dropping. Queries (`queries=True`) are sent one at a time and their replies awaited; they are off by
    default because replaying `motors/cmd` moves motors.

    A test harness either calls `run()` or iterates: `for msg in replayer: ...` publishes one message per
    step, so the test can wait for the consumer to acknowledge it before the next one; `after_publish`
    does the same as a callback. Call `wait_matching()` first so no sample goes out before its subscriber's
    declaration has reached the publisher. Tokens still declared at the end of the recording stay declared
    until `close()`.
    """

    def __init__(
        self, source: str | Path | ReadResult, session: zenoh.Session | None, *, speed: float = 1.0, fast: bool = False,
        only: Iterable[str] = (), exclude: Iterable[str] = (), prefix: str | None = None, timebase: str = "log",
        liveliness: bool = True, queries: bool = False, query_timeout_s: float = 5.0, skip_invalid: bool = False,
        after_publish: Callable[[RecordedMessage], None] | None = None,
    ) -> None:
        if speed <= 0:
            raise ValueError(f"speed must be > 0, not {speed}")
        if timebase not in ("log", "publish"):
            raise ValueError(f"timebase must be 'log' or 'publish', not {timebase!r}")
        self.result = source if isinstance(source, ReadResult) else read_recording(source)
        self.session = session
        self.speed, self.fast, self.timebase = speed, fast, timebase
        self.src_prefix = self.result.prefix
        self.prefix = prefix or self.src_prefix
        self.query_timeout_s = query_timeout_s
        self.after_publish = after_publish
        self.stats = ReplayStats()
        inc, exc = _expand(only, self.src_prefix), _expand(exclude, self.src_prefix)
        kinds = {SAMPLE} | ({LIVELINESS} if liveliness else set()) | ({QUERY} if queries else set())
        self.messages = [
            m for m in self.result.messages
            if m.kind in kinds and (not inc or any(k.includes(m.topic) for k in inc))
            and not any(k.includes(m.topic) for k in exc) and (m.valid or not skip_invalid)
        ]
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._live = msgspec.json.Decoder(LivelinessEvent)

    # --- set-up and teardown ------------------------------------------------------------------------
    def key(self, topic: str) -> str:
        """The key a recorded topic is replayed on (the prefix replaced when `prefix` is given)."""
        if self.prefix != self.src_prefix and topic.startswith(self.src_prefix + "/"):
            return self.prefix + topic[len(self.src_prefix):]
        return topic

    def _bus(self) -> zenoh.Session:
        if self.session is None:
            raise ValueError("this Replayer has no session (it only selects messages)")
        return self.session

    def _publisher(self, key: str, encoding: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._bus().declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE,
                encoding=zenoh.Encoding(encoding) if encoding else None)
            self._publishers[key] = pub
        return pub

    def wait_matching(self, timeout_s: float = 5.0) -> list[str]:
        """Declare every publisher and wait until each has a matching subscriber; returns the unmatched keys."""
        for m in self.messages:
            if m.kind == SAMPLE:
                self._publisher(self.key(m.topic), m.zenoh_encoding)
        deadline = time.monotonic() + timeout_s
        missing = []
        for key, pub in self._publishers.items():
            ev = threading.Event()
            listener = pub.declare_matching_listener(_set_when_matching(ev))
            try:
                if not pub.matching_status and not ev.wait(max(0.0, deadline - time.monotonic())):
                    missing.append(key)
            finally:
                listener.undeclare()
        return missing

    def close(self) -> None:
        for tok in self._tokens.values():
            tok.undeclare()
            self.stats.tokens_undeclared += 1
        self._tokens.clear()
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers.clear()

    def __enter__(self) -> Replayer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- replay -------------------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> ReplayStats:
        """Replay every selected message (stops early when `stop` is set); returns the stats."""
        for _ in self.iter(stop):
            pass
        return self.stats

    def __iter__(self) -> Iterator[RecordedMessage]:
        return self.iter()

    def iter(self, stop: threading.Event | None = None) -> Iterator[RecordedMessage]:
        """Publish the messages one by one, yielding each once it is out (the caller may block in between)."""
        stop = stop or threading.Event()
        t_of = (lambda m: m.log_time) if self.timebase == "log" else (lambda m: m.publish_time)
        base = t_of(self.messages[0]) if self.messages else 0
        t0 = time.perf_counter()
        due = 0.0
        for m in self.messages:
            if stop.is_set():
                break
            if not self.fast:
                due = max(due, (t_of(m) - base) * 1e-9 / self.speed)  # never backwards: order is kept
                self._wait_until(t0 + due, stop)
                self.stats.lateness_ms.append((time.perf_counter() - t0 - due) * 1e3)
            self._send(m)
            if self.after_publish is not None:
                self.after_publish(m)
            yield m
        self.stats.duration_s = time.perf_counter() - t0

    @staticmethod
    def _wait_until(t: float, stop: threading.Event) -> None:
        while (rem := t - time.perf_counter()) > SPIN_S:
            if stop.wait(rem - SPIN_S):
                return
        while time.perf_counter() < t:
            pass

    def send(self, m: RecordedMessage) -> None:
        """Publish one recorded message now (sample, token change or query), whatever its time."""
        self._send(m)

    def _send(self, m: RecordedMessage) -> None:
        key = self.key(m.topic)
        if not m.valid:
            self.stats.invalid_replayed += 1
        if m.kind == SAMPLE:
            self._publisher(key, m.zenoh_encoding).put(m.data)
            self.stats.published += 1
            self.stats.per_topic[key] = self.stats.per_topic.get(key, 0) + 1
        elif m.kind == LIVELINESS:
            self._token(m)
        elif m.kind == QUERY:
            self._query(key, m)

    def _token(self, m: RecordedMessage) -> None:
        try:
            ev = self._live.decode(m.data)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            log.warning("replay: bad liveliness event %r: %s", m.data[:80], exc)
            return
        key = self.key(ev.key)
        if ev.kind == "put" and key not in self._tokens:
            self._tokens[key] = self._bus().liveliness().declare_token(key)
            self.stats.tokens_declared += 1
        elif ev.kind == "delete" and key in self._tokens:
            self._tokens.pop(key).undeclare()
            self.stats.tokens_undeclared += 1

    def _query(self, key: str, m: RecordedMessage) -> None:
        self.stats.queries += 1
        for rep in self._bus().get(key, payload=m.data, timeout=self.query_timeout_s,
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    consolidation=zenoh.ConsolidationMode.NONE):
            if rep.ok is not None:
                self.stats.query_replies += 1
            else:
                self.stats.query_errors += 1


__all__ = ["ReplayStats", "Replayer"]
