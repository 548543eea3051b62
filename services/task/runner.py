"""The runner: one dispatcher thread that takes the inbox, supervises safety, drives the machine and steps.

The parts, each with one job: `inputs` (decoding, stamp window), `supervisor` (what must stop a run),
`engine` (the step coroutine), `outbox` (its queries), `stops` (acknowledged stops, e-stop escalation),
`commands` (the operator's commands), `status` (state and events), `heartbeat` (the deadman's beat), and
`RunContext` (what one run knows). This module wires them and owns the transitions and the ledger row.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from services.common.bus import Node
from services.common.clock import SimClock
from services.common.pseudonym import Pseudonymizer
from services.interfaces.task import TaskCommand, TaskEventKind, TaskReply
from services.interfaces.task import TaskStateName as S

from . import commands, interrupted
from .config import TaskParams
from .context import RunContext, Services
from .engine import StepEngine
from .heartbeat import HeartbeatThread, Liveness, raw_publish
from .inputs import FENCE, Inputs, declare, detections_feed, track_feed
from .inventory import Inventory
from .ledger import Ledger
from .machine import ACTIVE, SEQUENCE, STEPPING, Procedure, build_machine
from .ops import Step, StepFailed
from .outbox import Outbox, Transport, zenoh_transport
from .procedure import ProcedureConfig
from .records import Records
from .status import StatusPublisher, status_snapshot
from .stops import Stopper
from .supervisor import Cause, Supervisor, step_failure, withdraw_refusal
from .window import StampWindow
from .world import World

log = logging.getLogger(__name__)

StepFactory = Callable[[RunContext, S], Step]
TURN_S = 0.05  # the dispatcher turns at least this often with an empty inbox (heartbeat liveness, ticks)
STATE_PERIOD_S = 0.5
SLOW_S = 0.1  # a dispatch this slow eats most of the actuators' deadman: say so


class Runner:
    """Drives one run at a time. Only `MOTION_ALLOWED` states may send a motion command."""

    def __init__(self, node: Node, ledger: Ledger, params: ProcedureConfig, steps: StepFactory,
                 cfg: TaskParams | None = None, recording_path: str | None = None,
                 transport: Transport | None = None, connected: Callable[[], bool] | None = None,
                 monotonic: Callable[[], float] = time.monotonic, wall_ns: Callable[[], int] = time.time_ns,
                 pseudonym: Pseudonymizer | None = None) -> None:
        self.node, self.keys, self.ledger, self.params, self.steps = node, node.keys, ledger, params, steps
        # The service passes the deployment's key (services/task/service.py); without one (in-process tests),
        # a throwaway key: refs are consistent within this runner only.
        self.pseudonym = pseudonym or Pseudonymizer(os.urandom(32))
        self.cfg = cfg or TaskParams()
        self.procedures = [params.name]
        self._mono = monotonic
        self.window = StampWindow(self.cfg.clock, self.cfg.past_s, self.cfg.future_s, wall_ns)
        clock = node.clock if isinstance(node.clock, SimClock) else SimClock()
        self.world = World(clock=clock, history_s=self.cfg.history_s)
        self.inputs = Inputs(self.world, self.window)
        # Wanted while a locate waits (Until.feeds), and tool/track while the force loop runs.
        self.detections, self.track = detections_feed(node), track_feed(node)
        self.proc = Procedure()
        self.machine = build_machine(self.proc, after_state_change=self._after_change)
        self.status = StatusPublisher(self.keys, node.publish, node.seq, self.world.now_ns, lambda: self.ctx.run_id)
        tr, self._req_n = transport or zenoh_transport(node.session), 0
        # A bounded record of (state, command) of the motion commands sent: a test hook, never read here.
        self.motion_log: deque[tuple[S, str]] = deque(maxlen=4096)
        self.outbox = Outbox(tr, node._enqueue, self.status.note, lambda: self.state, monotonic,
                             lambda st, what: self.motion_log.append((st, what)))
        self.stops = Stopper(self.keys, tr, node._enqueue, self.status.note, node.publish, node.seq, self.next_id,
                             self.world.now_ns, self.cfg.stop_ack_s, self._on_escalate, monotonic)
        self.supervisor = Supervisor(self.world, params, connected or (lambda: True), monotonic,
                                     lambda: self.ctx.latches_handled)
        self.inventory = Inventory(ledger, len(params.pick.slots_mm), list(params.into_tube.tubes))
        self.records = Records(ledger, self.inventory, recording_path)
        self.services = Services(
            params=params, keys=self.keys, world=self.world, window=self.window, next_id=self.next_id,
            note=self.note, stops_settled=self.stops.settled, stops_failed=self.stops.failed,
            stop_stamps=self.stops.ack_stamps, consume_slot=self._consume_slot, consume_tube=self._consume_tube,
            record_mouth=lambda m: self.records.mouth(self.ctx.run_id, interrupted.mouth_json(m), self.world.now_ns()),
            seq=node.seq)
        self.ctx = RunContext(self.services)
        self.engine = StepEngine(self.world, lambda: self.ctx.mark, self.outbox.send, self._step_done,
                                 self._step_failed, self._step_bug, self._follow,
                                 lambda op: self.outbox.publish(op, node.publish))
        self.liveness = Liveness(monotonic)
        self.last_error: str | None = None
        self.cause: Cause | None = None
        self.run_start_ns, self._runs, self._trigger_reason, self._last_state = 0, 0, "", S.IDLE
        self._auto_withdrawals, self._next_state_s = 0, 0.0
        self.heartbeat: HeartbeatThread | None = None
        self.rearmed: str | None = None  # why the operator re-armed: the next preflight clears the latches
        interrupted.hold(self)

    @property
    def state(self) -> S:
        return self.proc.state

    def next_id(self) -> str:
        self._req_n += 1
        return f"task-{self._req_n}"

    def note(self, text: str) -> None:
        log.info("%s", text)
        self.status.note(TaskEventKind.NOTE, reason=text)

    def _follow(self, feeds: frozenset[str]) -> None:
        self.detections.follow(feeds, self.world)
        self.track.follow(feeds, self.world)

    # --- bus ----------------------------------------------------------------------------------------
    def declare(self) -> None:
        declare(self.node)

    def run(self, stop: threading.Event) -> None:
        self.heartbeat = hb = HeartbeatThread(self.keys, raw_publish(self.node), self.node.seq, self.liveness,
                                              self.cfg.heartbeat_s, self.cfg.stall_s)
        hb.beat_once()  # declares the publisher on this thread, before the heartbeat thread uses it
        hb.start()
        try:
            while not stop.is_set():
                self.liveness.turn()
                self.tick()
                try:
                    item = self.node.inbox.get(timeout=TURN_S)
                except queue.Empty:
                    continue
                t0 = time.monotonic()
                self.dispatch(item.tag, item.item)
                if (took := time.monotonic() - t0) > SLOW_S:
                    log.warning("dispatching %s took %.3f s", item.tag, took)
        finally:
            hb.close()
            self.shutdown("the task runner stopped")
            self.detections.close()
            self.track.close()

    def dispatch(self, tag: str, item: Any) -> None:
        try:
            self.handle(tag, item)
        except Exception as exc:
            # A bug anywhere in the runner must end in a safe stop, never in a dead runner holding motion.
            log.exception("runner failed on %s", tag)
            self.fail(Cause("bug", f"internal error in the task runner on {tag}: {exc!r}"))

    def handle(self, tag: str, item: Any) -> None:
        if tag == "cmd":
            self.node.serve(item, TaskCommand, self.command)  # type: ignore[arg-type]
            return
        if tag in ("reply", "reply_end"):
            self.status.hold()  # its event after the step acted: a locate's new subscription precedes it
            try:
                got = self.outbox.on_reply(*item) if tag == "reply" else self.outbox.on_end(item)
                if got is not None:
                    self.engine.deliver(*got)
            finally:
                self.status.flush()
        elif tag == "stop_reply":
            self.stops.on_reply(*item)
        elif tag == "stop_end":
            self.stops.on_end(*item)
        elif tag == "alive":
            self.inputs.on_alive(item)
        elif tag == FENCE:
            self.detections.fenced(item, self.world)
            self.track.fenced(item, self.world)
        else:  # the histories keep every input since the running run's mark (it only moves forward in a run)
            self.world.hold_ns = self.ctx.mark if self.state in STEPPING else None
            if not self.inputs.on_sample(tag, item):
                return
        self._supervise()
        self.engine.poll()

    def tick(self) -> None:
        """Wall-clock housekeeping of each dispatcher turn; no step decision depends on it."""
        now = self._mono()
        self.stops.tick()
        if self.supervisor.judging:
            self._supervise()
        if self.status.dirty or now >= self._next_state_s:
            self.status.publish_state(self.snapshot())
            self._next_state_s = now + STATE_PERIOD_S

    # --- commands -----------------------------------------------------------------------------------
    def command(self, cmd: TaskCommand) -> TaskReply:
        return commands.handle(self, cmd)

    def _consume_slot(self, slot: int, state: str) -> None:
        self.records.used_slot(self.ctx.run_id, slot, state, self.world.now_ns())
        self.status.dirty = True  # task/state carries the inventory

    def _consume_tube(self, tube: str) -> None:
        self.records.used_tube(self.ctx.run_id, tube, self.state, self.world.now_ns())
        self.status.dirty = True

    # --- machine ------------------------------------------------------------------------------------
    def fire(self, trigger: str, reason: str) -> None:
        self._trigger_reason = reason
        getattr(self.proc, trigger)()

    def _after_change(self) -> None:
        st, prev = self.state, self._last_state
        self.status.dirty = True
        self.records.transition(self.ctx.run_id, st, prev, self._trigger_reason, self.last_error, self.world.now_ns())
        # The ledger is written before the transition is announced: whoever sees the event sees the row.
        self.status.note(TaskEventKind.TRANSITION, source=prev, dest=st, reason=self._trigger_reason)
        log.info("%s -> %s (%s)", prev.value, st.value, self._trigger_reason)
        self._last_state = st
        self.engine.cancel()
        self.outbox.clear()
        if st in STEPPING:
            ctx = self.ctx
            self.engine.start(lambda: self.steps(ctx, st))
        elif st == S.FAULT:
            self._maybe_withdraw()

    def _maybe_withdraw(self) -> None:
        """After a fault with the swab in the mouth: the automatic withdrawal, where the fault allows it."""
        if not self.ctx.may_be_in_mouth():
            return
        why = withdraw_refusal(self.cause, self.world, self._auto_withdrawals)
        if why is not None:
            self.note(f"the swab may be in the mouth and is held there ({why}): clear the devices, "
                      "then `swab retreat` withdraws it")
            return
        assert self.cause is not None
        self._auto_withdrawals += 1
        self.fire("withdraw", f"automatic withdrawal after {self.cause.kind}: {self.cause.reason}")

    def _step_done(self) -> None:
        st = self.state
        if st == S.ABORTING:
            self.fire("aborted", "abort complete: out of the mouth, homed, vented")
        elif st == S.WITHDRAWING:
            if self.ctx.interrupted is not None:
                self.records.swab_out(self.ctx.run_id, "withdrawn after the restart by `swab retreat`",
                                      self.world.now_ns())
                self.ctx.interrupted = None
            self.records.mark_out(self.ctx.run_id, self.world.now_ns())
            self.fire("withdrawn", "withdrawn: the swab is out of the mouth (re-arm required)")
        elif st in ACTIVE:
            nxt = SEQUENCE[SEQUENCE.index(st) + 1]
            self.fire("advance", f"{st.value} complete -> {nxt.value}")

    def _step_failed(self, f: StepFailed) -> None:
        log.error("step %s failed: %s", self.state.value, f)
        cause, dest, self.last_error = step_failure(self.state, f, self.last_error)
        self.fail(cause, dest, self.ctx.mark)  # the step's own mark is current

    def _step_bug(self, exc: BaseException) -> None:
        self.fail(Cause("bug", f"internal error in step {self.state.value}: {exc!r}"))

    # --- safety -------------------------------------------------------------------------------------
    def _supervise(self) -> None:
        st = self.state
        if st not in STEPPING:
            return
        cause = self.supervisor.check(st)
        if cause is None:
            if self.supervisor.missing(st):
                self.stops.stop_all("a required service's token went away")
                self.engine.cancel()  # nothing resumes while the loss is judged
            cause = self.supervisor.verdict()
        if cause is not None:
            self.fail(cause, stamp_ns=cause.stamp_ns)

    def advance_mark(self, stamp_ns: int | None) -> None:
        """An event from outside the steps (a command, a fault) moves the steps' mark to its stamp: what
        waits next is timed from then, not from whenever a step last acted (a long pause, the gate)."""
        if stamp_ns is None or self.window.reason(stamp_ns) is not None:
            stamp_ns = self.world.now_ns()  # a command stamped far off this host's clock must not move it
        self.ctx.mark = max(self.ctx.mark, stamp_ns)

    def fail(self, cause: Cause, dest: S = S.FAULT, stamp_ns: int | None = None) -> None:
        """Stop the arm and the stage now, then go to `dest` (aborting: a controlled retreat; fault: hold).
        `stamp_ns`: of the input or command that caused it (None: the message clock now)."""
        st = self.state
        if st in STEPPING:
            self.advance_mark(stamp_ns)
        if self.last_error is None:
            self.last_error = cause.reason
        if dest == S.FAULT or self.cause is None:
            self.cause = cause
        if st in STEPPING:
            self.stops.stop_all(cause.reason)
        self.world.paused = False
        self.supervisor.reset()
        if dest == S.FAULT and st != S.FAULT:
            self.fire("fault", cause.reason)
        elif dest == S.ABORTING and st in ACTIVE:
            self.fire("abort", cause.reason)
        elif st not in STEPPING:
            log.error("%s (state %s)", cause.reason, st.value)

    def _on_escalate(self, reason: str) -> None:
        self.last_error = f"{self.last_error}; {reason}" if self.last_error else reason
        self.records.annotate(self.ctx.run_id, reason, self.world.now_ns())
        if self.state in STEPPING:
            self.fail(Cause("stop_unacked", reason))

    def shutdown(self, why: str) -> None:
        if self.state in STEPPING:
            self.stops.stop_all(why)
        self.records.interrupted(self.ctx.run_id, self.state, why, self.world.now_ns())

    snapshot = status_snapshot
