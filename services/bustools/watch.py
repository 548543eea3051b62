"""Subscriptions whose callbacks only enqueue a copy, and the period statistics of `swab hz` and `swab topics`."""

from __future__ import annotations

import itertools
import math
import queue
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from services.common.bus import undeclare_all


@dataclass(frozen=True)
class Received:
    """One sample as it arrived: key, bytes, Zenoh encoding, attachment and the local arrival time."""

    key: str
    payload: bytes
    encoding: str
    attachment: bytes | None
    rx_ns: int  # time.monotonic_ns() at the callback
    kind: str = "put"  # "delete": a liveliness token went away


class Tap:
    """Subscribers on key expressions; every callback only copies the sample into one queue.

    `payloads=False` keeps only keys and arrival times (`swab hz` on camera frames copies no JPEG).
    `liveliness=True` watches tokens instead (with history: the tokens already there come first).
    """

    def __init__(self, session: zenoh.Session, keys: Sequence[str], *, payloads: bool = True,
                 liveliness: bool = False) -> None:
        self.q: queue.SimpleQueue[Received] = queue.SimpleQueue()
        self._payloads = payloads
        self._subs: list[Any] = []
        try:
            for k in keys:
                if liveliness:
                    self._subs.append(session.liveliness().declare_subscriber(k, self._on, history=True))
                else:
                    self._subs.append(session.declare_subscriber(k, self._on))
        except BaseException:
            self.close()
            raise

    def _on(self, s: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        if self._payloads:
            att = s.attachment.to_bytes() if s.attachment is not None else None
            r = Received(str(s.key_expr), s.payload.to_bytes(), str(s.encoding), att, t,
                         "put" if s.kind == zenoh.SampleKind.PUT else "delete")
        else:
            r = Received(str(s.key_expr), b"", "", None, t)
        self.q.put(r)

    def get(self, timeout_s: float | None) -> Received | None:
        try:
            return self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> list[Received]:
        out = []
        while True:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        undeclare_all(self._subs)

    def __enter__(self) -> Tap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class PeriodStats:
    """Arrival statistics of one stream over a window, as `ros2 topic hz` prints them."""

    n: int  # samples in the window
    rate_hz: float  # 1 / mean period
    min_s: float
    max_s: float
    mean_s: float
    std_s: float

    def as_dict(self) -> dict[str, float | int]:
        return {"n": self.n, "rate_hz": self.rate_hz, "min_s": self.min_s, "max_s": self.max_s,
                "mean_s": self.mean_s, "std_s": self.std_s}


def period_stats(arrivals_ns: Sequence[int]) -> PeriodStats | None:
    """Stats of the periods between consecutive arrivals (None under two samples: no period yet).

    The rate comes from the periods, not from count / window: the first sample's delay after subscribing
    (the router learning of the subscriber) does not bias it.
    """
    if len(arrivals_ns) < 2:
        return None
    ts = sorted(arrivals_ns)
    periods = [(b - a) / 1e9 for a, b in itertools.pairwise(ts)]
    mean = sum(periods) / len(periods)
    std = math.sqrt(sum((p - mean) ** 2 for p in periods) / len(periods))
    return PeriodStats(n=len(ts), rate_hz=1.0 / mean if mean > 0 else math.inf, min_s=min(periods),
                       max_s=max(periods), mean_s=mean, std_s=std)
