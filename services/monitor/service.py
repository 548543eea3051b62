"""The monitor service: bus samples are queued by callbacks and logged to Rerun on the monitor's own thread."""

from __future__ import annotations

import collections
import contextlib
import logging
import queue
import threading
import time
from typing import Any

import msgspec
import rerun as rr
import zenoh

from services.common.bus import Inbound, Node, send_reply
from services.common.config import resolve
from services.common.messages import CodecError, decode
from services.common.runtime import stop_on_signals
from services.interfaces import topics
from services.interfaces.monitor import MonitorStats

from .body import load_view
from .config import THINNABLE, MonitorConfig, session_settings
from .handlers import HANDLERS, ON_DEMAND, REPLAY_ONLY, MonitorLogger
from .layout import blueprint, static_scene
from .sinks import Sinks
from .track import TrackFollower

log = logging.getLogger(__name__)

SERVICE = "monitor"
CAMERA = "tool/camera/frame"
# Periodic state streams (decimated to max_rate_hz, and thinned by Zenoh to [monitor.rates]); events and
# task/tool state changes never are.
RATE_LIMITED = THINNABLE
WAKE = "_wake"  # an inbox item that only wakes the loop (a camera frame or a stats query is waiting)
IDLE_WAIT_S = 0.5  # the loop's longest sleep with nothing queued (it wakes at once on anything)


# Fields that change from sample to sample of a stream at rest: stamps, sequence numbers, loop counters.
_VOLATILE = frozenset({"seq", "rate_hz", "overruns"})


def rest_content(msg: msgspec.Struct, tolerated: Any = ()) -> tuple[Any, ...]:
    """A sample's content but for its stamps, counters and `tolerated` fields: equal for two samples at rest."""
    return tuple(getattr(msg, f) for f in msg.__struct_fields__
                 if f not in _VOLATILE and f not in tolerated and not f.endswith(("_ns", "_seq")))


def frame_stamp(header: bytes | None, default_ns: int) -> int:
    """When the frame was taken: `stamp_ns` of its attachment (vision's FrameHeader), else the receive time."""
    if header:
        try:
            stamp = msgspec.json.decode(header).get("stamp_ns")
        except (msgspec.DecodeError, AttributeError):
            return default_ns
        if isinstance(stamp, int) and 0 <= stamp < 2**63:
            return stamp
    return default_ns


def stats_key(node: Node) -> str:
    keys = node.keys
    return keys.monitor_stats


class _Stamp(msgspec.Struct):
    stamp_ns: int = 0


_stamp = msgspec.json.Decoder(_Stamp)


class MonitorService:
    """Subscribes to every key in HANDLERS and logs each sample; never blocks a Zenoh thread.

    Every key but the camera goes through the node's inbox (bounded; a full inbox drops the new sample
    and counts it). Camera frames, the only large payloads, have their own small queue that drops the
    oldest frame, and are logged at most `camera_max_hz`. State streams are thinned by Zenoh to their
    `[monitor.rates]` ceiling before they reach Python (config.downsampling), then logged at most
    `max_rate_hz` by their source stamps, so a faster publisher cannot make the monitor fall behind. Stats queries
    have their own queue and are answered between two samples, never behind a backlog.
    """

    def __init__(self, cfg: MonitorConfig, node: Node, sinks: Sinks) -> None:
        self.p = cfg.monitor
        self.node = node
        self.sinks = sinks
        # drawn with the view static_scene registered for sinks.rec; plots sent every plot_flush_s
        self.logger = MonitorLogger(sinks.rec, batch_plots=True)
        self._last_flush = time.monotonic()
        self.camera: collections.deque[tuple[bytes, bytes | None, int]] = collections.deque(maxlen=self.p.camera_queue)
        self.queries: collections.deque[zenoh.Query] = collections.deque(maxlen=100)
        self.dropped_camera = 0
        self.skipped_camera = 0
        self.decimated = 0
        self.discarded = 0  # still queued when the shutdown drain ran out of time
        self._last_camera = 0.0
        self._period_ns = int(1e9 / self.p.max_rate_hz) if self.p.max_rate_hz > 0 else 0
        self._last_stamp: dict[str, int] = {}
        self._rest_ns = int(1e9 / self.p.rest_hz) if self.p.rest_hz > 0 else 0
        # per stream: content, tolerated values and stamp last logged
        self._rest: dict[str, tuple[tuple[Any, ...], tuple[float, ...], int]] = {}
        self._tolerance = self.p.rest_tolerance
        self.rested = 0  # samples of a stream at rest not logged (rest_hz), camera frames included
        self._last_jpeg: tuple[bytes, int] | None = None  # the frame last logged and its stamp
        self._stats_q: Any = None
        self.tracks = TrackFollower(node)

    def declare(self) -> None:
        for suffix in HANDLERS:
            if suffix in REPLAY_ONLY or suffix in ON_DEMAND:
                continue
            key = f"{self.node.keys.prefix}/{suffix}"
            if suffix == CAMERA:
                self.node.on_sample(key, self._on_camera)
            else:
                self.node.subscribe(key, suffix)
        self._stats_q = self.node.session.declare_queryable(stats_key(self.node), self._on_query)

    def undeclare(self) -> None:
        self.tracks.close()
        if self._stats_q is not None:
            self._stats_q.undeclare()
            self._stats_q = None

    def _wake(self) -> None:
        # A full inbox keeps the loop turning anyway: the wake-up is not needed then (and not a lost sample).
        with contextlib.suppress(queue.Full):
            self.node.inbox.put_nowait(Inbound(WAKE, None))

    def _on_query(self, query: zenoh.Query) -> None:
        self.queries.append(query)
        self._wake()

    def _on_camera(self, sample: zenoh.Sample) -> None:
        # Zenoh thread: copy out and append; a full deque silently drops its oldest frame.
        if len(self.camera) == self.camera.maxlen:
            self.dropped_camera += 1
        att = sample.attachment
        self.camera.append((sample.payload.to_bytes(), att.to_bytes() if att is not None else None, time.time_ns()))
        self._wake()

    def run(self, stop: threading.Event) -> None:
        next_stats = time.monotonic() + self.p.stats_period_s
        while not stop.is_set():
            self._answer()
            try:
                # Blocks until something arrives (samples, and a wake-up for a frame or a query), or a frame
                # held back by camera_max_hz is due: no polling while the bus is quiet.
                item = self.node.inbox.get(timeout=self._wait_s(next_stats))
            except queue.Empty:
                item = None
            if item is not None and item.tag != WAKE:
                self._handle(item.tag, item.item)
            self._camera()
            self._flush_plots()
            if time.monotonic() >= next_stats:
                next_stats += self.p.stats_period_s
                log.info("monitor: %s", self._summary())

    def _wait_s(self, next_stats: float) -> float:
        now = time.monotonic()
        until = min(next_stats, now + IDLE_WAIT_S)
        if self.camera:
            until = min(until, self._last_camera + 1.0 / self.p.camera_max_hz)
        if self.logger.plots is not None and self.logger.plots.pending:
            until = min(until, self._last_flush + self.p.plot_flush_s)
        return max(0.0, until - now)

    def _flush_plots(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_flush >= self.p.plot_flush_s:
            self.logger.flush_plots()
            self._last_flush = now

    def drain(self) -> None:
        """After the subscribers are gone: log what is still queued, within `drain_timeout_s`."""
        deadline = time.monotonic() + self.p.drain_timeout_s
        while time.monotonic() < deadline:
            try:
                item = self.node.inbox.get_nowait()
            except queue.Empty:
                break
            if item.tag != WAKE:
                self._handle(item.tag, item.item)
        self.discarded = self.node.inbox.qsize()
        if self.discarded:
            log.warning("monitor: %d queued samples not logged (shutdown drain took over %.1f s)",
                        self.discarded, self.p.drain_timeout_s)
        self._camera(force=True)
        self._flush_plots(force=True)

    def _answer(self) -> None:
        while self.queries:
            q = self.queries.popleft()
            try:
                send_reply(q, self.stats())
            finally:
                q.drop()

    def _handle(self, tag: str, item: object) -> None:
        assert isinstance(item, zenoh.Sample)
        payload = item.payload.to_bytes()
        if tag in RATE_LIMITED and (self._period_ns or self._rest_ns):
            msg: Any = None
            try:
                if self._rest_ns:
                    msg = decode(payload, topics.BY_SUFFIX[tag].type)
                    stamp = msg.stamp_ns
                else:
                    stamp = _stamp.decode(payload).stamp_ns
            except (msgspec.DecodeError, msgspec.ValidationError, CodecError):
                stamp = None  # the handler reports it
            if stamp is not None:
                last = self._last_stamp.get(tag)
                if self._period_ns and last is not None and 0 <= stamp - last < self._period_ns:
                    self.decimated += 1
                    return
                if msg is not None and self._at_rest(tag, msg):
                    self.rested += 1
                    return
                self._last_stamp[tag] = stamp
            self.logger.log_sample(tag, payload, time.time_ns(), msg)
            return
        self.logger.log_sample(tag, payload, time.time_ns())
        if tag == "task/state":
            self.tracks.on_task_state(payload)

    def _at_rest(self, tag: str, msg: Any) -> bool:
        """The same content as the sample last logged (each tolerated field within its tolerance of the value
        logged), less than 1 / rest_hz after it (by source stamp)."""
        tol = self._tolerance.get(tag, {})
        content = rest_content(msg, tol)
        values = tuple(float(getattr(msg, f)) for f in tol)
        last = self._rest.get(tag)
        if (last is not None and last[0] == content and 0 <= msg.stamp_ns - last[2] < self._rest_ns
                and all(abs(v - w) <= t for v, w, t in zip(values, last[1], tol.values(), strict=True))):
            return True
        self._rest[tag] = (content, values, msg.stamp_ns)
        return False

    def _camera(self, force: bool = False) -> None:
        if not self.camera:
            return
        now = time.monotonic()
        if not force and now - self._last_camera < 1.0 / self.p.camera_max_hz:
            return
        frames = []
        while self.camera:
            frames.append(self.camera.popleft())
        self.skipped_camera += len(frames) - 1
        self._last_camera = now
        payload, header, recv_ns = frames[-1]
        stamp = frame_stamp(header, recv_ns)
        # A still scene's frames are one JPEG under new stamps (the tool head reuses it): the view already
        # shows it, so it is logged again only at rest_hz, like any stream at rest; a new image at once.
        last = self._last_jpeg
        if (not force and self._rest_ns and last is not None and last[0] == payload
                and 0 <= stamp - last[1] < self._rest_ns):
            self.rested += 1
            return
        self._last_jpeg = (payload, stamp)
        self.logger.log_sample(CAMERA, payload, stamp)

    def stats(self) -> MonitorStats:
        lg = self.logger
        return MonitorStats(
            stamp_ns=self.node.clock.now_ns(), seq=self.node.seq("monitor/stats"),
            samples=dict(lg.samples), rows=dict(lg.rows), invalid=dict(lg.invalid),
            dropped_inbox=self.node.dropped, dropped_camera=self.dropped_camera,
            skipped_camera=self.skipped_camera, decimated=self.decimated, discarded=self.discarded,
            save=self.p.save, uri=self.sinks.uri,
        )

    def _summary(self) -> str:
        lg = self.logger
        total = sum(lg.samples.values())
        per_key = ", ".join(f"{k}={v}" for k, v in sorted(lg.samples.items()))
        bad = sum(lg.invalid.values())
        return (f"logged {total} samples ({per_key}); {sum(lg.rows.values())} rows in {len(lg.rows)} entities; "
                f"invalid {bad}, decimated {self.decimated}, at rest {self.rested}, inbox dropped {self.node.dropped}, "
                f"camera dropped {self.dropped_camera} (+{self.skipped_camera} over the rate limit), "
                f"discarded at shutdown {self.discarded}")

    def finish(self) -> str:
        """The final summary, logged to the process log and into the recording itself."""
        text = self._summary()
        self.logger.log("monitor/log", rr.TextLog(text, level="INFO"))
        return text


def main(cfg: MonitorConfig, config_path: str) -> None:
    p = cfg.monitor
    if p.station:
        p.station = str(resolve(config_path, p.station))
    view = load_view(resolve(config_path, p.robot) if p.robot else None,
                     resolve(config_path, p.vision) if p.vision else None, p.body)
    stop = threading.Event()
    stop_on_signals(stop)
    sinks = Sinks(p, blueprint())
    try:
        static_scene(sinks.rec, p.station or None, view)
        node = Node(SERVICE, cfg.bus, inbox_size=p.inbox_size, settings=session_settings(p, cfg.bus.prefix))
        svc = MonitorService(cfg, node, sinks)
        try:
            svc.declare()
            node.announce()
            log.info("monitor: up, logging %d keys under %s/", len(HANDLERS), node.keys.prefix)
            svc.run(stop)
        finally:
            svc.undeclare()
            node.close()
        svc.drain()
        log.info("monitor: stopped: %s", svc.finish())
    finally:
        sinks.close()
