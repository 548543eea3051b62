"""The operator's commands (`task/cmd`): each counts only in the state that expects it, else a reason."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from services.common.messages import encode
from services.interfaces.task import (
    Abort,
    ClearSwab,
    Confirm,
    Pause,
    Rearm,
    Refill,
    Resume,
    Retreat,
    Start,
    Status,
    TaskCommand,
    TaskEventKind,
    TaskReply,
    redact_command,
)
from services.interfaces.task import TaskStateName as S

from .context import RunContext
from .machine import ACTIVE
from .supervisor import Cause, devices_ready

if TYPE_CHECKING:
    from .runner import Runner

log = logging.getLogger(__name__)

IN_MOUTH = "the swab may still be in the patient's mouth"


def handle(rn: Runner, cmd: TaskCommand) -> TaskReply:
    """Apply a command, announce it on task/events, and reply with the state after it."""
    try:
        ok, reason = apply(rn, cmd)
    except Exception as exc:
        log.exception("command %s failed", type(cmd).__name__)
        rn.fail(Cause("bug", f"internal error in the task runner on {type(cmd).__name__.lower()}: {exc!r}"))
        ok, reason = False, f"internal error: {exc!r}"
    # The command as recordings keep it (a start's patient id redacted, as the recorder does with the query):
    # a replay of the recording echoes the same bytes.
    rn.status.note(TaskEventKind.COMMAND, trigger=f"task/{type(cmd).__name__.lower()}",
                   reason="accepted" if ok else "rejected: " + reason, request=redact_command(encode(cmd)).decode())
    return TaskReply(id=cmd.id, stamp_ns=rn.world.now_ns(), seq=rn.node.seq(rn.keys.task_cmd),
                     accepted=ok, reason=reason[:1024], state=rn.snapshot())


def apply(rn: Runner, cmd: TaskCommand) -> tuple[bool, str]:
    """Accept (True, note) or reject (False, why) `cmd`, acting on the runner when accepted."""
    st = rn.state
    if isinstance(cmd, Status):
        return True, ""
    if isinstance(cmd, Start):
        return _start(rn, cmd)
    if isinstance(cmd, Abort):
        if st in ACTIVE:
            rn.fail(Cause("abort", cmd.reason), S.ABORTING, cmd.stamp_ns)
            return True, ""
        if st == S.FAULT:
            if not rn.ctx.may_be_in_mouth():
                return False, "nothing to abort: the run has ended in fault; re-arm with `swab rearm`"
            return _withdraw(rn, f"operator abort in fault: {cmd.reason}", cmd.stamp_ns)
        if st == S.ABORTING:
            return False, "already aborting"
        if st == S.WITHDRAWING:
            return False, "the withdrawal from the mouth is running; `swab estop` stops everything"
        return False, f"no active run to abort (state {st.value})"
    if isinstance(cmd, Pause):
        if st not in ACTIVE:
            return False, f"no active run to pause (state {st.value})"
        if rn.world.paused:
            return False, "already paused"
        rn.world.paused = True
        rn.status.dirty = True
        return True, "the current motion segment finishes, then the run holds"
    if isinstance(cmd, Resume):
        if st not in ACTIVE:
            return False, f"cannot resume in state {st.value}"
        if not rn.world.paused:
            return False, "not paused"
        rn.world.paused = False
        rn.status.dirty = True
        rn.advance_mark(cmd.stamp_ns)  # the held motion's wait is timed from the resume, not the pause
        rn.engine.release()
        return True, ""
    if isinstance(cmd, Confirm):
        if not rn.ctx.gate.waiting or st != S.GO_TO_PATIENT:
            # Never latched: a confirmation counts only for the gate that is waiting now.
            return False, f"no confirmation is awaited (state {st.value})"
        rn.ctx.gate.confirmed = True
        rn.advance_mark(cmd.stamp_ns)
        rn.engine.poll()
        return True, ""
    if isinstance(cmd, Retreat):
        if st != S.FAULT:
            return False, f"retreat only from fault (state {st.value})"
        if not rn.ctx.may_be_in_mouth():
            return False, "the swab is not in the mouth: nothing to withdraw"
        if rn.ctx.interrupted is not None and rn.ctx.mouth is None:
            return False, (f"cannot withdraw: {rn.ctx.interrupted} before the mouth's axis was recorded, so the "
                           "insertion cannot be reconstructed from the measured stage offset; withdraw the swab by "
                           "hand, then confirm with `swab swab-out`")
        return _withdraw(rn, "operator retreat", cmd.stamp_ns)
    if isinstance(cmd, ClearSwab):
        return _clear_swab(rn, cmd)
    if isinstance(cmd, Rearm):
        if st != S.FAULT:
            return False, f"not in fault (state {st.value})"
        if rn.ctx.may_be_in_mouth():
            return False, f"{IN_MOUTH}: withdraw it first (`swab retreat`)"
        if rn.ctx.interrupted is not None:  # the restart's held run, measured out of the mouth now
            rn.records.swab_out(rn.ctx.run_id, "measured out of the mouth at re-arm", rn.world.now_ns())
            rn.ctx.interrupted = None
        rn.records.mark_out(rn.ctx.run_id, rn.world.now_ns())  # re-armed with the swab measured out
        rn.world.estop = None
        cause = rn.cause.kind if rn.cause is not None else "fault"
        rn.rearmed = f"operator re-armed after {cause}: {rn.last_error or ''}"[:512]
        rn.fire("rearm", "operator re-armed")
        return True, "the next start checks that the device latches (motors, stage, suction) are cleared"
    if isinstance(cmd, Refill):
        if st not in (S.IDLE, S.DONE, S.FAULT):
            return False, f"a run is active (state {st.value}): refill between runs"
        why = rn.inventory.refill(rn.world.now_ns(), cmd.slots, cmd.tubes)
        if why is not None:
            return False, why
        rn.status.dirty = True
        s = rn.inventory.stock()
        return True, f"slots full {s.slots_full}, tubes free {s.tubes_free}"
    return False, "unknown command"


def _clear_swab(rn: Runner, cmd: ClearSwab) -> tuple[bool, str]:
    ctx = rn.ctx
    if rn.state != S.FAULT or ctx.interrupted is None:
        return False, "no interrupted run holds the swab: `swab retreat` withdraws a swab in the mouth"
    text = f"the operator confirmed the swab is out of the mouth: {cmd.confirmation!r}"
    rn.records.swab_out(ctx.run_id, text, rn.world.now_ns())
    rn.note(f"{ctx.interrupted}: {text}")
    ctx.interrupted, ctx.mouth, ctx.entered = None, None, False
    rn.status.dirty = True
    return True, "recorded in the ledger; `swab rearm` next"


def _start(rn: Runner, cmd: Start) -> tuple[bool, str]:
    st = rn.state
    if rn.ctx.interrupted is not None:
        return False, (f"{rn.ctx.interrupted} and the swab may still be in the patient's mouth: `swab retreat` "
                       "withdraws it, or `swab swab-out --confirm TEXT` after checking it is out")
    if st not in (S.IDLE, S.DONE):
        return False, f"a run is active or not re-armed (state {st.value})"
    if cmd.procedure not in rn.procedures:
        return False, f"unknown procedure {cmd.procedure!r} (known: {', '.join(rn.procedures)})"
    if rn.ctx.may_be_in_mouth():
        return False, f"{IN_MOUTH}: withdraw it first"
    why = rn.window.reason(cmd.stamp_ns)
    if why is not None:
        return False, f"command {why}"
    earlier = None if cmd.force else rn.ledger.by_sample(cmd.sample_id)
    if earlier is not None:
        return False, (f"sample {cmd.sample_id} was already used by run {earlier.run_id} ({earlier.outcome}): "
                       "use a new sample id, or force the reuse (`swab run --force`)")
    took = rn.inventory.take()
    if isinstance(took, str):
        return False, took
    slot, tube = took
    rn.window.accept(cmd.stamp_ns, "start")
    rn.world.stamp(cmd.stamp_ns)
    try:
        begin_run(rn, cmd, slot, tube)
    except Exception as exc:  # sqlite3.IntegrityError and friends: no run without a ledger row
        return False, f"ledger: {exc}"
    # No patient in the reason: task/state carries the ref, and a replay (whose start has the redacted id and
    # whose key is another) gives the same reason.
    rn.fire("start", f"start {cmd.procedure} sample {cmd.sample_id} (slot {slot}, tube {tube})")
    return True, ""


def begin_run(rn: Runner, cmd: Start, slot: int, tube: str) -> None:
    """A fresh context for an accepted start, and its ledger row."""
    rn._runs += 1
    run_id = f"{cmd.sample_id}-{rn.world.now_ns()}-{rn._runs}"
    while rn.ledger.get(run_id) is not None:  # a restarted runner counts from 1 again
        rn._runs += 1
        run_id = f"{cmd.sample_id}-{rn.world.now_ns()}-{rn._runs}"
    ref = rn.pseudonym.ref(cmd.patient_id)
    rn.records.begin(run_id, cmd, ref, slot, rn.world.now_ns())
    log.info("run %s: sample %s, patient %s", run_id, cmd.sample_id, ref)
    rn.ctx = RunContext(rn.services, run_id=run_id, sample_id=cmd.sample_id, patient_ref=ref,
                        slot=slot, tube=tube, mark=cmd.stamp_ns, rearmed=rn.rearmed)
    rn.rearmed = None
    rn.last_error, rn.cause = None, None
    rn.run_start_ns = rn.world.now_ns()
    rn.world.paused = False
    rn.world.estop = None
    rn._auto_withdrawals = 0
    rn.stops.reset()
    rn.supervisor.reset()


def _withdraw(rn: Runner, why: str, stamp_ns: int) -> tuple[bool, str]:
    not_ready = devices_ready(rn.world)
    if not_ready is not None:
        return False, f"cannot withdraw: {not_ready}"
    if not rn.stops.settled():
        return False, "cannot withdraw: a stop is still waiting for its acknowledgement"
    rn.world.estop = None  # the devices were cleared by the operator: only a new e-stop counts now
    rn.advance_mark(stamp_ns)
    stale = rn.stops.failed()
    if stale:
        # Stops that went unacknowledged while the devices were cut off (router down, a frozen process)
        # are history: the devices answer again, and the withdrawal plans from what they measure now.
        rn.note(f"before the withdrawal: earlier unacknowledged stops ({'; '.join(stale)}) are superseded "
                "by fresh stops")
    rn.stops.reset()
    # A fresh acknowledged stop of the arm and the stage: it re-establishes that both answer and are at
    # rest, and its replies carry the measured state the withdrawal starts from.
    rn.stops.stop_all("before the withdrawal: re-establish the devices' measured state")
    rn.fire("withdraw", why)
    return True, "withdrawing the swab slowly along the measured insertion axis"
