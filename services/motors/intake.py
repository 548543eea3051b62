"""Motor commands from the queryable to the control thread: size-bounded, prepared off the command thread, acked."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, InvalidStateError, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, cast

import msgspec
import zenoh

from services.common.bus import Node, RequestFailed
from services.common.encoding import json_encoding
from services.common.messages import CodecError, ErrorBody, ErrorReply, decode, peek_id
from services.common.runtime import ThrottledLog
from services.interfaces.motors import (
    MAX_REQUEST_BYTES,
    MAX_TRAJECTORY_POINTS,
    Home,
    MotorCommand,
    MotorReply,
    Move,
    Trajectory,
)

from .controller import Controller
from .planning import Prepared

log = logging.getLogger(__name__)

# Requests up to this size (every command but a long trajectory) are decoded on the command thread, in
# microseconds; larger ones are decoded on the worker, so nothing big ever sits on the command thread.
MAX_INLINE_BYTES = 16_384
# Requests waiting for the worker at once; more are refused `overloaded` (each holds its payload).
MAX_PREPARING = 8
# A command that the control loop has not taken by then is dropped, and the reply says nothing was done.
HANDOFF_WAIT_S = 2.0
MAX_REPLANS = 3
PLANNED = (Move, Trajectory, Home)  # need the client check (may ask the network) and planning: the worker
BAD_INPUT = ("malformed", "invalid_message", "too_large", "overloaded")


@dataclass
class Job:
    """One request: its query, arrival number, and the future the control thread settles."""

    query: zenoh.Query
    arrival: int
    deadline: float
    future: Future[MotorReply] = field(default_factory=Future)
    rid: str | None = None
    prep: Prepared | None = None
    replans: int = 0
    received_ns: int = 0
    # A motion the worker refused: the control thread answers it, `cancelled` first if a stop cut it.
    cmd: MotorCommand | None = None
    refused: RequestFailed | None = None


def settle(fut: Future[MotorReply], result: MotorReply | None = None, exc: BaseException | None = None) -> None:
    """Complete a future unless it was cancelled meanwhile (timed out, or the service is stopping)."""
    try:
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(cast(MotorReply, result))
    except InvalidStateError:
        pass


class Intake:
    """Turns queries into `Job`s on `handoff` for the control thread; every reply goes out on one reply thread.

    The command thread only checks the size, decodes small requests and routes; the worker decodes large
    ones, checks the client and plans; the control thread accepts or rejects and settles the future after
    the cycle that applied it (so the reply carries that cycle's measurement); the reply thread encodes
    and sends. A stop therefore never waits behind a trajectory being prepared.
    """

    def __init__(self, node: Node, ctl: Controller, beat: Callable[[str], None],
                 client_alive: Callable[[str], bool]) -> None:
        self.node = node
        self.ctl = ctl
        self.beat = beat
        self.client_alive = client_alive
        self.handoff: queue.SimpleQueue[Job] = queue.SimpleQueue()
        self.worker = ThreadPoolExecutor(1, thread_name_prefix="motors-prepare")
        self.replier = ThreadPoolExecutor(1, thread_name_prefix="motors-reply")
        self.slots = threading.BoundedSemaphore(MAX_PREPARING)
        self.arrived = 0  # written by the command thread only; read by the control thread
        self.pending: list[Job] = []
        self.stopping = False
        self.bad = ThrottledLog(log, "bad motor command refused", level=logging.WARNING)
        self.refused = ThrottledLog(log, "motor command refused", level=logging.WARNING)

    # --- command thread ---------------------------------------------------------------------------
    def submit(self, query: zenoh.Query) -> None:
        self.arrived += 1
        job = Job(query, self.arrived, time.monotonic() + HANDOFF_WAIT_S, received_ns=self.node.clock.now_ns())
        job.future.add_done_callback(self._finished_cb(job))
        self.pending.append(job)
        payload = query.payload
        size = len(payload) if payload is not None else 0
        if size > MAX_REQUEST_BYTES:
            settle(job.future, exc=RequestFailed(
                "too_large", f"request of {size} bytes exceeds the limit of {MAX_REQUEST_BYTES} bytes "
                f"(a trajectory of at most {MAX_TRAJECTORY_POINTS} setpoints); it was not decoded"))
            return
        if size > MAX_INLINE_BYTES:
            self._to_worker(job, payload, None)
            return
        cmd = self._decode(job, payload.to_bytes() if payload is not None else b"")
        if cmd is not None:
            self._route(job, cmd, on_worker=False)

    def expire(self) -> None:
        """Drop answered jobs; cancel the ones the control loop has not taken in time."""
        now = time.monotonic()
        keep = []
        for job in self.pending:
            if job.future.done():
                continue
            if now > job.deadline and job.future.cancel():
                continue
            keep.append(job)
        self.pending = keep

    def _decode(self, job: Job, data: bytes) -> MotorCommand | None:
        try:
            return decode(data, cast(Any, MotorCommand))
        except CodecError as exc:
            job.rid = peek_id(data)
            settle(job.future, exc=RequestFailed(exc.code, str(exc)))
            return None

    def _route(self, job: Job, cmd: MotorCommand, on_worker: bool) -> None:
        job.rid = cmd.id
        self.beat(cmd.client)  # a command counts as a heartbeat of its client
        if not isinstance(cmd, PLANNED):
            job.prep = Prepared(cmd)
            self.handoff.put(job)
        elif on_worker:
            self._prepare(job, cmd)
        else:
            self._to_worker(job, None, cmd)

    def _to_worker(self, job: Job, payload: zenoh.ZBytes | None, cmd: MotorCommand | None) -> None:
        if not self.slots.acquire(blocking=False):
            settle(job.future, exc=RequestFailed(
                "overloaded", f"{MAX_PREPARING} requests are already being prepared: retry later"))
            return
        try:
            self.worker.submit(self._work, job, payload, cmd)
        except RuntimeError:  # shut down: the service is stopping
            self.slots.release()
            job.future.cancel()

    # --- worker thread ----------------------------------------------------------------------------
    def _work(self, job: Job, payload: zenoh.ZBytes | None, cmd: MotorCommand | None) -> None:
        try:
            if job.future.cancelled():
                return
            if cmd is None:
                cmd = self._decode(job, payload.to_bytes() if payload is not None else b"")
                if cmd is None:
                    return
                self._route(job, cmd, on_worker=True)
            else:
                self._prepare(job, cmd)
        finally:
            self.slots.release()

    def _prepare(self, job: Job, cmd: MotorCommand) -> None:
        try:
            if job.future.cancelled():
                return
            if not self.client_alive(cmd.client):
                raise RequestFailed(
                    "no_client", f"client {cmd.client!r} has no liveliness token at "
                    f"{self.node.keys.alive(cmd.client)}: declare one (and send heartbeats) before commanding motion")
            job.prep = self.ctl.prepare(cmd)
            self.handoff.put(job)
        except RequestFailed as exc:
            # Its checks may have used a position a stop left behind: the control thread answers it, with
            # `cancelled` when a stop, hold or disable came first (the same rule as for a prepared one).
            job.cmd, job.refused = cmd, exc
            self.handoff.put(job)
        except Exception as exc:  # a bug must cost one request, never the service
            log.exception("preparing %s failed", job.rid)
            settle(job.future, exc=RequestFailed("internal", f"{type(exc).__name__}: {exc}"))

    # --- control thread ---------------------------------------------------------------------------
    def replan(self, job: Job) -> None:
        """The motors moved since `job` was planned: plan it again on the worker (it stays claimed)."""
        assert job.prep is not None
        job.replans += 1
        if job.replans > MAX_REPLANS:
            settle(job.future, exc=RequestFailed("busy", "the motors kept moving while this was planned: retry"))
            return
        try:
            self.worker.submit(self._prepare, job, job.prep.cmd)
        except RuntimeError:
            settle(job.future, exc=RequestFailed("stopping", "the motors service is stopping; nothing was done"))

    # --- reply thread -----------------------------------------------------------------------------
    def _finished_cb(self, job: Job) -> Callable[[Future[MotorReply]], None]:
        return lambda _f: self._finished(job)

    def _finished(self, job: Job) -> None:
        try:
            self.replier.submit(self._send, job)
        except RuntimeError:  # the reply thread is gone: the service is stopping
            job.query.drop()

    def _send(self, job: Job) -> None:
        f = job.future
        try:
            if f.cancelled():
                if self.stopping:
                    self._error(job, "stopping", "the motors service is stopping; nothing was done")
                else:
                    self._error(job, "timeout", "the control loop did not take the command in time; nothing was done")
                return
            exc = f.exception()
            if exc is None:
                rep = f.result()
                rep.seq = self.node.seq(self.node.keys.motors_cmd)
                self.node.reply(job.query, rep)
            elif isinstance(exc, RequestFailed):
                self._error(job, exc.code, str(exc))
            else:
                self._error(job, "internal", f"{type(exc).__name__}: {exc}")
        except Exception as exc:
            log.error("reply to motor command %s failed: %s", job.rid, exc)
        finally:
            job.query.drop()  # the final reply goes out only when the query is dropped

    def _error(self, job: Job, code: str, message: str) -> None:
        (self.bad if code in BAD_INPUT else self.refused)(f"{job.rid}: {code}: {message[:300]}")
        err = ErrorReply(id=job.rid, error=ErrorBody(code=code, message=message[:1024]),
                         stamp_ns=self.node.clock.now_ns(), seq=self.node.seq(f"{self.node.keys.motors_cmd}#err"))
        job.query.reply_err(msgspec.json.encode(err), encoding=json_encoding(ErrorReply))

    # --- shutdown ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Answer everything still pending ("stopping"), after the control thread has ended."""
        self.stopping = True
        self.worker.shutdown(wait=True, cancel_futures=True)
        for job in self.pending:
            if not job.future.cancel():
                settle(job.future, exc=RequestFailed("stopping", "the motors service is stopping"))
        self.pending.clear()
        self.replier.shutdown(wait=True)
