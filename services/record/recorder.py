"""Record every sample, liveliness change and query under a prefix into an MCAP file, in small chunks."""

from __future__ import annotations

import json
import logging
import queue
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from services.common.bus import json_encoding, undeclare_all
from services.common.keys import Keys
from services.interfaces.record import RecordStatus
from services.interfaces.task import redact_command

from .foxglove_derive import FoxgloveDeriver
from .schemas import LIVELINESS, QUERY, SAMPLE, LivelinessEvent
from .sink import CHANNEL_META, RECORDER_END_META, RECORDER_META, McapSink

log = logging.getLogger(__name__)

CHUNK_SIZE = 64 * 1024
FLUSH_INTERVAL_S = 0.25


_live_encoder = msgspec.json.Encoder()
_Item = tuple[str, str, bytes, str, int, bytes | None]


@dataclass
class RecordStats:
    """Counts of one recording: everything received was written unless `dropped` says otherwise."""

    path: str
    received: int = 0
    written: int = 0
    dropped: int = 0
    chunks: int = 0
    bytes: int = 0
    derived: int = 0  # messages of the derived Foxglove channels (not in received/written)
    per_topic: dict[str, int] = field(default_factory=dict)


class Recorder:
    """Subscribes to `keys` (default `<prefix>/**`), the liveliness tokens and (optionally) queries.

    Zenoh callbacks only append to an unbounded queue (nothing is ever dropped; a warning is logged when
    the backlog grows); one writer thread writes MCAP. A chunk is closed and flushed to the OS every
    `chunk_size` bytes or `flush_interval_s`, so a kill -9 loses at most the chunk being filled.
    `start()` declares `<prefix>/alive/recorder` once every subscription is in place.
    Queries are recorded by a queryable that never replies (declared `complete=False`, dropped at once).
    `foxglove` (default on) adds the derived Foxglove channels (services/record/foxglove_derive.py): True
    builds them from the project's station, robot and tool-head configs; a FoxgloveDeriver is used as given.
    """

    def __init__(
        self, session: zenoh.Session, path: str | Path, prefix: str = "swab", keys: list[str] | None = None,
        chunk_size: int = CHUNK_SIZE, flush_interval_s: float = FLUSH_INTERVAL_S, queries: bool = True,
        liveliness: bool = True, compression: str = "zstd", token: bool = True,
        foxglove: bool | FoxgloveDeriver = True,
    ) -> None:
        self.session = session
        self.path = Path(path)
        self.keys = Keys(prefix)
        self.exprs = list(keys) if keys else [self.keys.everything]
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.queries = queries
        self.liveliness = liveliness
        self.compression = compression
        self.token_key = self.keys.alive("recorder")
        # Not in Keys yet: the recorder's status queryable (`?received=N&timeout=S` waits for N written).
        self.status_key = self.keys.record_status
        self._status: list[tuple[zenoh.Query, int, float]] = []
        self._token_wanted = token
        self.stats = RecordStats(str(self.path))
        # (kind, key, payload, encoding, receive ns, attachment): the camera's FrameHeader is in the attachment.
        self._q: queue.SimpleQueue[_Item | zenoh.Query | None] = queue.SimpleQueue()
        self.foxglove = (FoxgloveDeriver.from_configs(prefix) if foxglove is True else foxglove) or None
        self._declared: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._thread: threading.Thread | None = None
        self._sink: McapSink | None = None
        self._error: BaseException | None = None

    # --- life cycle ---------------------------------------------------------------------------------
    def start(self) -> Recorder:
        self._sink = McapSink(self.path, self.keys.prefix, {
            "keys": json.dumps(self.exprs), "host": socket.gethostname(), "chunk_size": str(self.chunk_size),
            "flush_interval_s": str(self.flush_interval_s), "queries": str(self.queries).lower(),
            "liveliness": str(self.liveliness).lower(), "foxglove": str(self.foxglove is not None).lower()},
            self.compression)
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        try:
            self._declared.append(self.session.declare_queryable(self.status_key, self._q.put))
            for expr in self.exprs:
                self._declared.append(self.session.declare_subscriber(expr, self._on_sample))
                if self.queries:
                    self._declared.append(self.session.declare_queryable(expr, self._on_query, complete=False))
            if self.liveliness:
                self._declared.append(self.session.liveliness().declare_subscriber(
                    self.keys.alive_all, self._on_alive, history=True))
            if self._token_wanted:
                self._token = self.session.liveliness().declare_token(self.token_key)
        except BaseException:
            self.stop()
            raise
        log.info("recording %s to %s", ", ".join(self.exprs), self.path)
        return self

    def stop(self) -> RecordStats:
        """Undeclare everything, write what is queued, finish the file (summary and footer)."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        undeclare_all(self._declared)
        if self._thread is not None:
            self._q.put(None)
            self._thread.join()
            self._thread = None
        if self._sink is not None:
            self._sink.close({"received": str(self.stats.received), "written": str(self.stats.written),
                              "dropped": str(self.stats.dropped)})
            self.stats.chunks = self._sink.chunks
            self._sink = None
        self.stats.bytes = self.path.stat().st_size if self.path.exists() else 0
        if self._error is not None:
            raise RuntimeError(f"recorder writer failed: {self._error}") from self._error
        return self.stats

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- Zenoh callbacks: copy and enqueue, nothing else ---------------------------------------------
    def _on_sample(self, s: zenoh.Sample) -> None:
        if s.kind == zenoh.SampleKind.PUT:
            att = s.attachment
            self._q.put((SAMPLE, str(s.key_expr), s.payload.to_bytes(), str(s.encoding), time.time_ns(),
                         att.to_bytes() if att is not None else None))

    def _on_query(self, q: zenoh.Query) -> None:
        try:
            if str(q.key_expr) == self.status_key:
                return
            payload = q.payload.to_bytes() if q.payload is not None else b""
            enc = str(q.encoding) if q.encoding is not None else ""
            self._q.put((QUERY, str(q.key_expr), payload, enc, time.time_ns(), None))
        finally:
            q.drop()  # never answer and never hold the query: the querier waits for every queryable

    def _on_alive(self, s: zenoh.Sample) -> None:
        key = str(s.key_expr)
        if key == self.token_key:
            return
        kind = "put" if s.kind == zenoh.SampleKind.PUT else "delete"
        self._q.put((LIVELINESS, key, _live_encoder.encode(LivelinessEvent(key=key, kind=kind)), "", time.time_ns(),
                     None))

    # --- writer thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        sink = self._sink
        assert sink is not None
        first_pending = 0.0
        warned = 0
        try:
            while True:
                timeout = max(0.0, first_pending + self.flush_interval_s - time.monotonic()) if sink.pending else None
                if self._status:
                    wait = max(0.0, min(d for _, _, d in self._status) - time.monotonic())
                    timeout = wait if timeout is None else min(timeout, wait)
                try:
                    item = self._q.get(timeout=timeout)
                except queue.Empty:
                    item = ("", "", b"", "", 0, None)
                if item is None:
                    break
                if isinstance(item, zenoh.Query):
                    self._status_query(item)
                elif item[0]:
                    kind, key, payload, enc, recv, att = item
                    if kind == QUERY:  # a start's patient id never reaches the file (docs/privacy.md)
                        payload = redact_command(payload)
                    sink.write(kind, key, payload, enc, recv)
                    if kind == SAMPLE and self.foxglove is not None:
                        for d in self.foxglove.derive(key, payload, att, recv):
                            sink.write_derived(d.topic, d.schema_name, d.data, recv, d.publish_ns)
                            self.stats.derived += 1
                    self.stats.received += 1
                    self.stats.written += 1
                    self.stats.per_topic[item[1]] = self.stats.per_topic.get(item[1], 0) + 1
                    if first_pending == 0.0:
                        first_pending = time.monotonic()
                    backlog = self._q.qsize()
                    if backlog > 100_000 and backlog > 2 * warned:
                        warned = backlog
                        log.warning("recorder backlog %d samples (writing is slower than the bus)", backlog)
                if sink.pending and (sink.pending >= self.chunk_size
                                     or time.monotonic() - first_pending >= self.flush_interval_s):
                    sink.flush()
                    first_pending = 0.0
                if self._status:
                    self._answer_status()
            self._answer_status(final=True)
        except BaseException as exc:  # counted as dropped; stop() raises it
            self._error = exc
            log.exception("recorder writer failed")
            while (rest := self._q.get()) is not None:
                if isinstance(rest, zenoh.Query):
                    rest.drop()
                else:
                    self.stats.dropped += 1

    # --- status queries (answered by the writer thread, so "written" means in the file's current chunk) ---
    def _status_query(self, q: zenoh.Query) -> None:
        try:
            need = int(q.parameters.get("received", "0") or 0)
            timeout = float(q.parameters.get("timeout", "10") or 10)
        except ValueError:
            need, timeout = 0, 0.0
        self._status.append((q, need, time.monotonic() + timeout))

    def _answer_status(self, final: bool = False) -> None:
        now, keep = time.monotonic(), []
        for q, need, deadline in self._status:
            if final or self.stats.written >= need or now >= deadline:
                try:
                    body = RecordStatus(path=str(self.path), received=self.stats.received,
                                        written=self.stats.written, dropped=self.stats.dropped,
                                        chunks=self._sink.chunks if self._sink else 0)
                    q.reply(self.status_key, msgspec.json.encode(body), encoding=json_encoding(RecordStatus))
                finally:
                    q.drop()
            else:
                keep.append((q, need, deadline))
        self._status = keep


__all__ = ["CHANNEL_META", "CHUNK_SIZE", "RECORDER_END_META", "RECORDER_META", "McapSink", "RecordStats", "Recorder"]
