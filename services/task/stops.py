"""Acknowledged stops of the arm and the stage: each stop's reply is awaited, retried once, then the e-stop.

The devices reply to `stop` once their control loop applied it, with their measured state. A stop that is
not acknowledged within `ack_s` is sent again; a second failure publishes the e-stop (source "task",
reason naming the device), which every actuator latches on its own. All of it goes into the task events.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec

from services.common.keys import Keys
from services.common.messages import CodecError, ErrorReply, decode, encode
from services.interfaces import motors as mm
from services.interfaces.platform import BaseCmd, BaseReply, BaseRequest
from services.interfaces.safety import EStop
from services.interfaces.task import TaskEventKind

from .outbox import Note, Transport

log = logging.getLogger(__name__)

CLIENT = "task"
ATTEMPTS = 2  # the stop and one retry


@dataclass
class Device:
    name: str  # "arm" or "stage"
    key: str
    reply_type: type
    status: str = "idle"  # idle (no stop asked), pending, acked, escalated
    attempt: int = 0
    rid: str | None = None
    sent_s: float = 0.0
    reason: str = ""
    reply: Any = None  # the acknowledging reply: the device's measured state
    failures: list[str] = field(default_factory=list)


class Stopper:
    def __init__(self, keys: Keys, transport: Transport, enqueue: Callable[[str, Any], None], note: Note,
                 publish: Callable[[str, msgspec.Struct], None], seq: Callable[[str], int], next_id: Callable[[], str],
                 now_ns: Callable[[], int], ack_s: float, on_escalate: Callable[[str], None],
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.keys, self.transport, self._enqueue, self._note = keys, transport, enqueue, note
        self._publish, self._seq, self._next_id, self._now_ns = publish, seq, next_id, now_ns
        self.ack_s = ack_s
        self._on_escalate = on_escalate
        self._mono = monotonic
        self.devices = {
            "arm": Device("arm", keys.motors_cmd, mm.MotorReply),
            "stage": Device("stage", keys.base_cmd, BaseReply),
        }
        self.estops = 0

    # --- asking -------------------------------------------------------------------------------------
    def stop_all(self, reason: str) -> None:
        """Stop the arm and the stage now. A device whose stop is in flight keeps that one."""
        for d in self.devices.values():
            if d.status in ("pending", "escalated"):
                continue  # in flight already, or given up: the e-stop is out and latches that device
            d.status, d.attempt, d.reply, d.reason, d.failures = "pending", 0, None, reason, []
            self._send(d)

    def _msg(self, d: Device, rid: str) -> msgspec.Struct:
        now = self._now_ns()
        if d.name == "arm":
            return mm.Stop(id=rid, stamp_ns=now, seq=0, client=CLIENT)
        return BaseRequest(id=rid, stamp_ns=now, seq=0, cmd=BaseCmd.STOP, client=CLIENT)

    def _send(self, d: Device) -> None:
        d.attempt += 1
        d.rid = rid = self._next_id()
        d.sent_s = self._mono()
        payload = encode(self._msg(d, rid))
        name, enq = d.name, self._enqueue
        self._note(TaskEventKind.COMMAND, key=d.key, trigger=type(self._msg(d, rid)).__name__,
                   reason=f"stop the {name} (attempt {d.attempt} of {ATTEMPTS})", request=payload.decode())
        try:
            self.transport(d.key, payload, lambda r: enq("stop_reply", (name, rid, r)),
                           lambda: enq("stop_end", (name, rid)), self.ack_s)
        except Exception as exc:  # a dead session: the same as no reply
            self._failed(d, f"could not send: {exc}")

    def reset(self) -> None:
        """A new run: no stop asked yet."""
        for d in self.devices.values():
            d.status, d.attempt, d.rid, d.reply, d.failures = "idle", 0, None, None, []

    # --- answers ------------------------------------------------------------------------------------
    def on_reply(self, name: str, rid: str, reply: Any) -> None:
        d = self.devices[name]
        if d.rid != rid or d.status != "pending":
            return  # a late answer to an attempt already given up
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            ms = (self._mono() - d.sent_s) * 1e3
            # The latency goes with the reply event (a replay compares notes, and timing is not a decision).
            self._note(TaskEventKind.COMMAND, key=d.key, trigger="reply", reason=f"acknowledged in {ms:.0f} ms",
                       reply=data.decode(errors="replace"))
            try:
                d.reply = decode(data, d.reply_type)
            except CodecError as exc:
                self._failed(d, f"bad reply: {exc}")
                return
            d.status = "acked"
            log.info("%s stop acknowledged in %.0f ms", name, ms)
            self._note(TaskEventKind.NOTE, reason=f"{name} stop acknowledged: {_state(d.reply)}")
            return
        data = reply.err.payload.to_bytes()
        self._note(TaskEventKind.COMMAND, key=d.key, trigger="error", reply=data.decode(errors="replace"))
        try:
            e = decode(data, ErrorReply)
            self._failed(d, f"rejected: {e.error.code}: {e.error.message}")
        except CodecError:
            self._failed(d, f"rejected: {data[:200]!r}")

    def on_end(self, name: str, rid: str) -> None:
        d = self.devices[name]
        if d.rid == rid and d.status == "pending":
            self._failed(d, f"no reply within {self.ack_s:g} s")

    def tick(self) -> None:
        """The ack deadline on this host's clock, in case the transport never ends a query."""
        for d in self.devices.values():
            if d.status == "pending" and self._mono() - d.sent_s > self.ack_s * 2:
                self._failed(d, f"no reply within {self.ack_s:g} s")

    def _failed(self, d: Device, why: str) -> None:
        d.failures.append(why)
        log.error("%s stop attempt %d failed: %s", d.name, d.attempt, why)
        if d.attempt < ATTEMPTS:
            self._send(d)
            return
        d.status, d.rid = "escalated", None
        reason = f"{d.name} did not acknowledge the stop ({'; '.join(d.failures)}): e-stop"
        self.estops += 1
        k = self.keys.safety_estop
        self._publish(k, EStop(stamp_ns=time.time_ns(), seq=self._seq(k), source=CLIENT, reason=reason[:1024]))
        self._note(TaskEventKind.NOTE, reason=f"e-stop published: {reason}")
        self._on_escalate(reason)

    # --- status -------------------------------------------------------------------------------------
    def settled(self) -> bool:
        return all(d.status != "pending" for d in self.devices.values())

    def failed(self) -> list[str]:
        return [f"{d.name}: {'; '.join(d.failures)}" for d in self.devices.values() if d.status == "escalated"]

    def ack_stamps(self) -> list[int]:
        return [int(d.reply.stamp_ns) for d in self.devices.values() if d.status == "acked" and d.reply is not None]


def _state(rep: Any) -> str:
    if isinstance(rep, BaseReply):
        return f"status {rep.status.value}, offset {[round(v, 2) for v in rep.offset_mm]} mm, moving {rep.moving}"
    return f"status {getattr(rep, 'status', '?')}"
