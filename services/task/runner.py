"""The runner: one thread that takes inputs, supervises safety, drives the machine and the step coroutines."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np
import zenoh

from services.common.bus import Node
from services.common.clock import SimClock
from services.common.messages import CodecError, ErrorReply, decode, encode
from services.interfaces.platform import BaseCmd, BaseRequest
from services.interfaces.safety import Heartbeat
from services.motors import messages as mm

from . import inputs
from .ledger import Ledger
from .machine import ACTIVE, MOTION_ALLOWED, SEQUENCE, Procedure, build_machine
from .messages import (
    Abort,
    Confirm,
    Pause,
    Rearm,
    Resume,
    Start,
    Status,
    TaskCommand,
    TaskEvent,
    TaskEventKind,
    TaskReply,
    TaskState,
)
from .messages import TaskStateName as S
from .ops import Op, Query, Step, StepFailed, Until
from .procedure import ProcedureConfig
from .world import World

log = logging.getLogger(__name__)

StepFactory = Callable[["Runner", S], Step]


class Runner:
    """Drives one run at a time. Only `MOTION_ALLOWED` states may send a motion command."""

    def __init__(self, node: Node, ledger: Ledger, params: ProcedureConfig, steps: StepFactory,
                 heartbeat_s: float = 0.2, recording_path: str | None = None) -> None:
        self.node = node
        self.keys = node.keys
        self.ledger = ledger
        self.params = params
        self.steps = steps
        self.required = list(params.required_services)
        self.procedures = [params.name]
        self.heartbeat_s = heartbeat_s
        self.recording_path = recording_path
        self.world = World(clock=node.clock) if isinstance(node.clock, SimClock) else World()
        self.proc = Procedure()
        self.machine = build_machine(self.proc, after_state_change=self._after_change)
        self.run_id: str | None = None
        self.sample_id: str | None = None
        self.patient_id: str | None = None
        self.tube_id: str | None = None
        self.phase = ""
        self.last_error: str | None = None
        self.run_start_ns = 0
        self._gen: Step | None = None
        self._op: Op | None = None
        self._held: Query | None = None  # a motion query held by a pause
        self._pending: dict[str, Query] = {}
        self._replied: set[str] = set()
        self._req_n = 0
        self._runs = 0
        self._trigger_reason = ""
        self._dirty = True
        self.motion_log: list[tuple[S, str]] = []  # (state, command) of every motion command sent
        self._reset_run()

    def _reset_run(self) -> None:
        """What a step learns during a run (poses, what is held): forgotten at every start."""
        self.alpha_cmd: list[float] = [0.0, 0.0, 0.0, 0.0]
        self.swab_held = False
        self.base_station: str | None = None
        self.base_offset = np.zeros(3)  # stage offset from its station's nominal pose (robot base axes)
        self.rim_offset = np.zeros(3)
        self.mouth: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.array([0.0, 0.0, 1.0]))
        self.rim: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.array([0.0, 0.0, 1.0]))
        self.in_mouth = False
        self.entry_offset = np.zeros(3)
        # The deterministic "now" of the steps: the stamp of the last reply or input a step acted on
        # (never the arrival-dependent clock), so that a replay picks the same inputs (see moves.mark).
        self.mark = 0
        self._fault_after_abort = False

    def note(self, text: str) -> None:
        log.info("%s", text)
        self._note(TaskEventKind.NOTE, reason=text)

    def set_phase(self, text: str) -> None:
        self.phase = text
        self._dirty = True

    # --- bus ----------------------------------------------------------------------------------------
    def declare(self) -> None:
        k = self.keys
        self.node.queryable(k.task_cmd, "cmd")
        for key, tag in inputs.SUBSCRIPTIONS(k):
            self.node.subscribe(key, tag)
        self.node.watch_alive(k.alive("*"), "alive")

    @property
    def state(self) -> S:
        return self.proc.state

    def run(self, stop: threading.Event) -> None:
        next_pub = next_hb = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            # Publishing and heartbeats are paced by wall time; no decision depends on them.
            if now >= next_pub or self._dirty:
                self.publish_state()
                next_pub = now + 0.5
            if now >= next_hb:
                self._heartbeat()
                next_hb = now + self.heartbeat_s
            try:
                item = self.node.inbox.get(timeout=max(0.0, min(next_pub, next_hb) - time.monotonic()))
            except queue.Empty:
                continue
            try:
                self.handle(item.tag, item.item)
            except Exception:
                # A bug in a step must end in a safe stop, never in a dead runner that still holds motion.
                log.exception("runner failed on %s", item.tag)
                self._fail_safe(S.FAULT, "internal error in the task runner")

    def handle(self, tag: str, item: Any) -> None:
        if tag == "cmd":
            self.node.serve(item, TaskCommand, self.command)  # type: ignore[arg-type]
            return
        if tag == "reply":
            self._on_reply(*item)
        elif tag == "reply_end":
            self._on_reply_end(item)
        elif tag == "alive":
            inputs.on_alive(self.world, item)
        else:
            try:
                inputs.on_sample(self.world, tag, item)
            except CodecError as exc:
                log.warning("ignored bad %s sample: %s", tag, exc)
                return
        self._supervise()
        self._poll()

    # --- commands -----------------------------------------------------------------------------------
    def command(self, cmd: TaskCommand) -> TaskReply:
        ok, reason = self._apply(cmd)
        self._note(TaskEventKind.COMMAND, trigger=f"task/{type(cmd).__name__.lower()}",
                   reason=("accepted" if ok else "rejected: " + reason), request=encode(cmd).decode())
        return TaskReply(id=cmd.id, stamp_ns=self.world.now_ns(), seq=self.node.seq(self.keys.task_cmd),
                         accepted=ok, reason=reason, state=self.snapshot())

    def _apply(self, cmd: TaskCommand) -> tuple[bool, str]:
        st = self.state
        if isinstance(cmd, Status):
            return True, ""
        if isinstance(cmd, Start):
            if st not in (S.IDLE, S.DONE):
                return False, f"a run is active or not re-armed (state {st.value})"
            if cmd.procedure not in self.procedures:
                return False, f"unknown procedure {cmd.procedure!r} (known: {', '.join(self.procedures)})"
            self.world.stamp(cmd.stamp_ns)
            self._runs += 1
            self.run_id = f"{cmd.sample_id}-{self.world.now_ns()}-{self._runs}"
            self.sample_id, self.patient_id, self.tube_id = cmd.sample_id, cmd.patient_id, None
            self.last_error = None
            self.run_start_ns = self.world.now_ns()
            self.world.paused = False
            self.world.confirmed = False
            self.world.estop = None
            self._reset_run()
            self.mark = cmd.stamp_ns
            try:
                self.ledger.start(self.run_id, cmd.sample_id, cmd.patient_id, cmd.procedure, self.run_start_ns,
                                  self.recording_path)
            except Exception as exc:  # sqlite3.IntegrityError and friends: no run without a ledger row
                return False, f"ledger: {exc}"
            self._fire("start", f"start {cmd.procedure} sample {cmd.sample_id} patient {cmd.patient_id}")
            return True, ""
        if isinstance(cmd, Abort):
            if st not in ACTIVE:
                # Abort is always accepted: outside a run there is simply nothing to abort.
                return True, f"nothing to abort (state {st.value})"
            self._fail_safe(S.ABORTING, cmd.reason)
            return True, ""
        if isinstance(cmd, Pause):
            if st not in ACTIVE:
                return False, f"no active run to pause (state {st.value})"
            self.world.paused = True
            self._dirty = True
            return True, "the current motion segment finishes, then the run holds"
        if isinstance(cmd, Resume):
            if not self.world.paused:
                return False, "not paused"
            if st not in ACTIVE:
                return False, f"cannot resume in state {st.value}"
            self.world.paused = False
            self._dirty = True
            if self._held is not None:
                q, self._held = self._held, None
                self._send(q)
            return True, ""
        if isinstance(cmd, Confirm):
            if st not in ACTIVE:
                return False, f"nothing to confirm (state {st.value})"
            self.world.confirmed = True
            self._poll()
            return True, ""
        if isinstance(cmd, Rearm):
            if st != S.FAULT:
                return False, f"not in fault (state {st.value})"
            self._fire("rearm", "operator re-armed")
            return True, ""
        return False, "unknown command"

    # --- machine ------------------------------------------------------------------------------------
    def _fire(self, trigger: str, reason: str) -> None:
        self._trigger_reason = reason
        getattr(self.proc, trigger)()

    def _after_change(self) -> None:
        st = self.state
        self._dirty = True
        if self.run_id is not None:
            if st in ACTIVE or st == S.ABORTING:
                self.ledger.step(self.run_id, st.value, self.world.now_ns(), self.tube_id)
            elif st == S.DONE:
                self.ledger.finish(self.run_id, "success", self.world.now_ns())
            elif st == S.FAULT:
                self.ledger.finish(self.run_id, "fault", self.world.now_ns(), self.last_error)
            elif st == S.IDLE and self._last_state == S.ABORTING:
                self.ledger.finish(self.run_id, "aborted", self.world.now_ns(), self.last_error)
        # The ledger is written before the transition is announced: whoever sees the event sees the row.
        self._note(TaskEventKind.TRANSITION, dest=st, trigger="", reason=self._trigger_reason)
        log.info("-> %s (%s)", st.value, self._trigger_reason)
        self._last_state = st
        self._gen, self._op, self._held = None, None, None
        self._pending.clear()
        if st in ACTIVE or st == S.ABORTING:
            self._gen = self.steps(self, st)
            self._resume(None, None)

    _last_state: S = S.IDLE

    # --- step engine --------------------------------------------------------------------------------
    def _resume(self, value: Any, exc: BaseException | None) -> None:
        gen = self._gen
        while gen is not None and gen is self._gen:
            try:
                op = gen.throw(exc) if exc is not None else gen.send(value)
            except StopIteration:
                self._step_done()
                return
            except StepFailed as f:
                self._step_failed(f)
                return
            value, exc = None, None
            self._op = op
            if isinstance(op, Query):
                if op.motion and self.world.paused:
                    self._held = op
                    return
                self._send(op)
                return
            op.started_ns = self.mark
            got = op.check(self.world)
            if got is None or got is False:
                return
            value = got

    def _poll(self) -> None:
        op = self._op
        if not isinstance(op, Until) or self._gen is None:
            return
        got = op.check(self.world)
        if got is not None and got is not False:
            self._op = None
            self._resume(got, None)
            return
        assert op.started_ns is not None
        if self.world.age_s(op.started_ns) > op.timeout_s:
            self._op = None
            self._resume(None, StepFailed("timeout", f"{op.what}: not within {op.timeout_s:.1f} s", True))

    def _step_done(self) -> None:
        st = self.state
        self._gen, self._op = None, None
        if st == S.ABORTING:
            if self._fault_after_abort:
                self._fire("fault", f"retracted and homed after: {self.last_error}")
            else:
                self._fire("aborted", "abort complete: safe pose, vented, homed")
        elif st in ACTIVE:
            nxt = SEQUENCE[SEQUENCE.index(st) + 1]
            self._fire("advance", f"{st.value} complete -> {nxt.value}")

    def _step_failed(self, f: StepFailed) -> None:
        self.last_error = f"{self.state.value}: {f}"
        log.error("step failed: %s", self.last_error)
        if self.state == S.ABORTING:
            self._fail_safe(S.FAULT, f"abort could not complete: {f}")
        else:
            self._fail_safe(S.ABORTING, str(f))

    # --- outgoing queries ---------------------------------------------------------------------------
    def next_id(self) -> str:
        self._req_n += 1
        return f"task-{self._req_n}"

    def _send(self, q: Query) -> None:
        rid = getattr(q.msg, "id")  # noqa: B009 - every request carries one
        if q.motion and self.state not in MOTION_ALLOWED:
            raise AssertionError(f"motion command in state {self.state.value}")
        if q.motion:
            self.motion_log.append((self.state, type(q.msg).__name__))
        self._pending[rid] = q
        payload = encode(q.msg)
        log.debug("send %s %s on %s", rid, type(q.msg).__name__, q.key)
        inbox_put = self.node._enqueue
        self.query(q.key, payload, lambda r: inbox_put("reply", (rid, r)), lambda: inbox_put("reply_end", rid),
                   q.timeout_s)
        self._note(TaskEventKind.COMMAND, key=q.key, trigger=type(q.msg).__name__, request=payload.decode())

    def query(self, key: str, payload: bytes, on_reply: Callable[[zenoh.Reply], None],
              on_end: Callable[[], None] | None, timeout_s: float) -> None:
        """Send a query without waiting: replies and the end of the query arrive through the inbox."""
        handler: Any = zenoh.handlers.Callback(on_reply, on_end) if on_end else on_reply
        self.node.session.get(key, handler, payload=payload, timeout=timeout_s,
                              consolidation=zenoh.ConsolidationMode.NONE)

    def _on_reply(self, rid: str, reply: zenoh.Reply) -> None:
        log.debug("reply %s (%s)", rid, "ok" if reply.ok is not None else "error")
        q = self._pending.pop(rid, None)
        if q is None:
            return
        self._replied.add(rid)
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            self._note(TaskEventKind.COMMAND, key=q.key, trigger="reply", reply=data.decode(errors="replace"))
            try:
                value: Any = decode(data, q.reply_type)
            except CodecError as exc:
                self._resume_if(q, None, StepFailed("bad_reply", f"{q.key}: {exc}"))
                return
            if getattr(value, "accepted", True) is False:
                self._resume_if(q, None, StepFailed("rejected", f"{q.key}: {getattr(value, 'reason', '')}"))
                return
            self._resume_if(q, value, None)
            return
        assert reply.err is not None
        data = reply.err.payload.to_bytes()
        self._note(TaskEventKind.COMMAND, key=q.key, trigger="error", reply=data.decode(errors="replace"))
        try:
            err = decode(data, ErrorReply)
            f = StepFailed(err.error.code, f"{q.key}: {err.error.message}")
        except CodecError:
            f = StepFailed("error", f"{q.key}: {data[:200]!r}")
        self._resume_if(q, None, f)

    def _on_reply_end(self, rid: str) -> None:
        if rid in self._replied:
            self._replied.discard(rid)
            return
        q = self._pending.pop(rid, None)
        if q is not None:
            self._resume_if(q, None, StepFailed("timeout", f"no reply from {q.key} within {q.timeout_s} s", True))

    def _resume_if(self, q: Query, value: Any, exc: StepFailed | None) -> None:
        if self._op is q:
            self._op = None
            self._resume(value, exc)

    # --- safety -------------------------------------------------------------------------------------
    def _supervise(self) -> None:
        st = self.state
        if st not in ACTIVE and st != S.ABORTING:
            return
        w = self.world
        reason = None
        if w.estop is not None:
            reason = f"e-stop: {w.estop}"
        elif w.motors is not None and w.motors.status in (mm.MotorStatus.FAULT, mm.MotorStatus.ESTOP):
            reason = f"motors {w.motors.status.value}: {w.motors.fault or ''}"
        elif st != S.PREFLIGHT:  # preflight waits for the required services itself, with its own timeout
            lost = [s for s in self.required if s not in w.alive]
            if lost:
                reason = f"required service lost: {', '.join(lost)}"
        limit = self.params.sample.force_limit_n
        if reason is None and st == S.SAMPLE and w.force is not None and abs(w.force.force_n) > limit:
            # Over-force in the throat: stop now, retract out of the mouth and home, then demand a re-arm.
            self.last_error = f"over-force {w.force.force_n:.2f} N > {limit:.2f} N in the throat"
            self._fault_after_abort = True
            self._fail_safe(S.ABORTING, self.last_error)
            return
        if reason is not None:
            self.last_error = reason
            self._fail_safe(S.FAULT, reason)

    def _fail_safe(self, dest: S, reason: str) -> None:
        """Stop motion now, then go to `dest` (aborting: a controlled retract; fault: hold still)."""
        if self.last_error is None:
            self.last_error = reason
        self._stop_motion()
        if dest == S.FAULT and self.state != S.FAULT:
            self._fire("fault", reason)
        elif dest == S.ABORTING and self.state in ACTIVE:
            self._fire("abort", reason)

    def _stop_motion(self) -> None:
        """Stop the arm and the base now. Fire and forget: a stop waits behind nothing."""
        stops: list[tuple[str, msgspec.Struct]] = [
            (self.keys.motors_cmd, mm.Stop(id=self.next_id(), stamp_ns=self.world.now_ns(), seq=0, client="task")),
            (self.keys.base_cmd, BaseRequest(id=self.next_id(), stamp_ns=self.world.now_ns(), seq=0,
                                                 cmd=BaseCmd.STOP)),
        ]
        for key, msg in stops:
            payload = encode(msg)
            self.query(key, payload, _ignore, None, 1.0)
            self._note(TaskEventKind.COMMAND, key=key, trigger=type(msg).__name__, request=payload.decode())

    def _heartbeat(self) -> None:
        self.node.publish(self.keys.safety_heartbeat, Heartbeat(
            stamp_ns=time.time_ns(), seq=self.node.seq(self.keys.safety_heartbeat), client="task"))

    # --- status -------------------------------------------------------------------------------------
    def snapshot(self) -> TaskState:
        st = self.state
        n = len(SEQUENCE)
        i = SEQUENCE.index(st) + 1 if st in SEQUENCE else (n if st == S.DONE else 0)
        elapsed = self.world.age_s(self.run_start_ns) if self.run_id else 0.0
        return TaskState(
            stamp_ns=self.world.now_ns(), seq=self.node.seq(self.keys.task_state), state=st, step=i, n_steps=n,
            progress=i / n if st != S.DONE else 1.0, run_id=self.run_id, sample_id=self.sample_id,
            patient_id=self.patient_id, elapsed_s=min(max(elapsed, 0.0), 86_400.0), paused=self.world.paused,
            waiting_confirm=self.phase == "waiting for operator confirmation", phase=self.phase[:1024],
            last_error=self.last_error[:1024] if self.last_error else None,
        )

    def publish_state(self) -> None:
        self._dirty = False
        self.node.publish(self.keys.task_state, self.snapshot())

    def _note(self, kind: TaskEventKind, dest: S | None = None, trigger: str = "", reason: str = "",
              key: str = "", request: str = "", reply: str = "") -> None:
        ev = TaskEvent(stamp_ns=self.world.now_ns(), seq=self.node.seq(self.keys.task_events), kind=kind,
                       run_id=self.run_id, dest=dest, trigger=trigger[:1024], reason=reason[:1024], key=key,
                       request=request, reply=reply)
        self.node.publish(self.keys.task_events, ev)


def _ignore(_reply: zenoh.Reply) -> None:
    return None
