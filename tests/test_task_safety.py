"""The swab and the patient, in-process on the fake station: the withdrawal out of the mouth, retreats from the
measured state, commands that count only where they are expected, and the station's inventory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.interfaces.kinematics import PlanRequest
from services.interfaces.platform import BaseStatus
from services.interfaces.task import Abort, Confirm, Rearm, Refill, Retreat, Start
from services.interfaces.task import TaskStateName as S
from services.task.ledger import Ledger
from services.task.steps import make_step

from .task_fakes import token
from .task_station import cmd, make, notes, queries, start, transitions
from .test_task_machine import GATED

END = (S.DONE, S.FAULT, S.IDLE)


def _in_sample(r, st, depth_mm: float = 60.0) -> None:
    start(r, st)
    assert st.run(lambda: r.state == S.SAMPLE and st.depth_mm() > depth_mm, 200), (r.state, r.last_error)


def _withdrawal_moves(st, since: int) -> list:
    return [q for q in queries(st, "base/cmd")[since:] if b'"move"' in q.payload or b'"goto"' in q.payload]


def _check_out_and_never_dragged(r, st) -> None:
    """Out in front of the mouth, and the stage never left the patient while the swab was inside."""
    assert st.station == "patient" and st.depth_mm() == pytest.approx(-r.params.sample.approach_mm, abs=0.5)
    assert not r.ctx.may_be_in_mouth()
    inside = False
    for station, off in st.stage_offsets:
        if inside:
            assert station == "patient", "the stage left the patient with the swab in the mouth"
        inside = station == "patient" and off[2] - st.entry()[2] > -2.0


# --- E: a fault in the throat -----------------------------------------------------------------------
def _over_force(r, st) -> None:
    # The patient leans in mid-insertion: the wall is suddenly 6 mm behind the swab tip (3 N, over the limit).
    st.wall_mm = st.depth_mm() - 6.0


def _lost_vision(r, st) -> None:
    st.kill("vision")


def _bug(r, st) -> None:
    def boom(w):
        raise ZeroDivisionError("a bug in a wait condition")
    from services.task.ops import Until

    r.engine.op = Until(boom, 1.0, "a buggy wait")  # the step's next check blows up


@pytest.mark.parametrize("inject", [_over_force, _lost_vision, _bug])
def test_a_fault_in_the_throat_withdraws_the_swab_automatically(tmp_path: Path, inject):
    r, st = make(tmp_path)
    _in_sample(r, st, 40.0)
    n_base = len(queries(st, "base/cmd"))
    inject(r, st)
    assert st.run(lambda: r.state == S.FAULT and r._last_state == S.FAULT and S.WITHDRAWING.value in
                  transitions(st), 120), (transitions(st), r.last_error)
    assert transitions(st)[-3:] == ["fault", "withdrawing", "fault"], transitions(st)
    moves = _withdrawal_moves(st, n_base)
    assert len(moves) == 1 and b'"goto"' not in moves[0].payload, [m.payload for m in moves]
    req = moves[0].msg(__import__("services.interfaces.platform", fromlist=["BaseRequest"]).BaseRequest)
    assert req.speed_mm_s == r.params.sample.withdraw_speed_mm_s
    d = np.asarray(req.delta_mm)
    assert d[2] < 0 and np.linalg.norm(d[:2]) < 3.5  # back out along the measured insertion (+z is in)
    _check_out_and_never_dragged(r, st)
    (row,) = r.ledger.runs()
    assert row.outcome == "fault" and "withdrawn" in (row.failure_reason or ""), row
    # Re-arm, and the next run starts from out here: to the holder without crossing the mouth.
    assert cmd(r, st, Rearm).accepted
    st.wall_mm = 100.0
    st.deliver("alive", token(st.node.keys.alive("vision")))
    start(r, st, "S2")
    assert st.run(lambda: r.state in END, 200) and r.state == S.DONE, r.last_error
    _check_out_and_never_dragged_after_all(st)


def _check_out_and_never_dragged_after_all(st) -> None:
    inside = False
    for station, off in st.stage_offsets:
        if inside:
            assert station == "patient"
        inside = station == "patient" and off[2] - st.entry()[2] > -2.0


def test_an_estop_in_the_throat_holds_until_the_operator_retreats(tmp_path: Path):
    r, st = make(tmp_path)
    _in_sample(r, st)
    st.estop()
    st.run(lambda: False, 2.0)
    assert r.state == S.FAULT and S.WITHDRAWING.value not in transitions(st)  # no motion after an e-stop
    assert r.ctx.may_be_in_mouth() and r.snapshot().swab_in_mouth
    rep = cmd(r, st, Rearm)
    assert not rep.accepted and "mouth" in rep.reason, rep.reason
    assert not cmd(r, st, Start, sample_id="S2", patient_id="P1").accepted
    for c in (Retreat, Abort):
        rep = cmd(r, st, c)
        assert not rep.accepted and "estop" in rep.reason, rep.reason  # the devices are still latched
    st.clear()  # the operator releases the e-stop and clears both devices
    st.run(lambda: False, 0.1)
    assert cmd(r, st, Retreat).accepted
    assert st.run(lambda: r.state == S.FAULT, 60) and transitions(st)[-2:] == ["withdrawing", "fault"]
    _check_out_and_never_dragged(r, st)
    assert cmd(r, st, Rearm).accepted


def test_abort_in_the_mouth_withdraws_then_homes(tmp_path: Path):
    r, st = make(tmp_path)
    _in_sample(r, st)
    n_base = len(queries(st, "base/cmd"))
    assert cmd(r, st, Abort).accepted
    assert st.run(lambda: r.state in END, 120) and r.state == S.IDLE, r.last_error
    moves = _withdrawal_moves(st, n_base)
    assert b'"move"' in moves[0].payload and b'"goto"' in moves[1].payload  # out first, then home
    assert any(n.startswith("withdrawing: measured insertion") for n in notes(st))
    _check_out_and_never_dragged_after_all(st)


def test_abort_during_an_arm_motion_plans_the_retreat_from_the_measured_angles(tmp_path: Path):
    """The retreat used to start from the commanded angles: the motors refused the jump, and it faulted."""
    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB and st.m_status == "moving", 60)
    st.run(lambda: False, 0.5)  # half way through the 45 deg survey move
    assert cmd(r, st, Abort).accepted
    assert st.run(lambda: r.state in END, 60) and r.state == S.IDLE, r.last_error
    plans = [q.msg(PlanRequest) for q in queries(st, "kinematics/plan")]
    home = plans[-1]
    assert 0.05 < home.start_alpha_rad[1] < 0.7 and home.target_alpha_rad == [0.0] * 4, home.start_alpha_rad


# --- F: commands that count only in the state that expects them -------------------------------------
def test_an_early_confirm_is_rejected_and_never_latched(tmp_path: Path):
    r, st = make(tmp_path, params=GATED)
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB, 60)
    rep = cmd(r, st, Confirm)
    assert not rep.accepted and "no confirmation is awaited" in rep.reason
    assert st.run(lambda: r.ctx.gate.waiting, 120)
    st.run(lambda: False, 5.0)
    assert r.state == S.GO_TO_PATIENT and r.snapshot().waiting_confirm  # still waiting for the operator
    assert cmd(r, st, Confirm).accepted
    assert st.run(lambda: r.state == S.SAMPLE, 5)
    assert not cmd(r, st, Confirm).accepted


# --- I: the inventory ---------------------------------------------------------------------------------
def test_two_runs_in_a_row_take_the_next_slot_and_tube(tmp_path: Path):
    r, st = make(tmp_path)
    for n in (1, 2):
        start(r, st, f"S{n}")
        assert st.run(lambda: r.state in END, 200) and r.state == S.DONE, r.last_error
    assert st.picked == [0, 1] and st.tubes_filled == ["t1", "t2"]
    rows = {x.sample_id: (x.slot, x.tube_id, x.outcome) for x in r.ledger.runs()}
    assert rows == {"S1": (0, "t1", "success"), "S2": (1, "t2", "success")}
    assert r.snapshot().slots_full == [2, 3] and r.snapshot().tubes_free == ["t3", "t4"]


def test_the_inventory_survives_a_restart_refuses_when_empty_and_refills(tmp_path: Path):
    r, _ = make(tmp_path)
    for slot in range(4):
        r.inventory.use_slot(slot, "x", 1)
    r.ledger.close()
    # A new runner on the same database: what was used stays used.
    r2, st2 = make(tmp_path, ledger=Ledger(tmp_path / "ledger.sqlite"))
    rep = cmd(r2, st2, Start, sample_id="S1", patient_id="P1")
    assert not rep.accepted and "holder is empty" in rep.reason
    rep = cmd(r2, st2, Refill, slots=[3])
    assert rep.accepted and r2.inventory.stock().slots_full == [3]
    assert start(r2, st2).accepted and r2.ctx.slot == 3
    r2.ledger.close()


def test_a_slot_that_will_not_seal_is_not_taken_again(tmp_path: Path):
    r, st = make(tmp_path)
    st.full_slots = {1, 2, 3}  # slot 0 is empty: nothing to seal on
    start(r, st)
    assert st.run(lambda: r.state in END, 200) and r.state == S.IDLE and "seal_failed" in (r.last_error or "")
    assert r.inventory.stock().slots_full == [1, 2, 3]
    start(r, st, "S2")
    assert st.run(lambda: r.state in END, 200) and r.state == S.DONE, r.last_error
    assert st.picked == [1]


def test_steps_read_and_write_the_run_context_only(tmp_path: Path):
    r, st = make(tmp_path, steps=make_step)
    start(r, st)
    assert r.ctx.run_id and r.ctx.slot == 0 and r.ctx.tube == "t1"
    for name in ("alpha_cmd", "base_offset", "mouth", "mark", "swab_held", "base_station", "in_mouth"):
        assert not hasattr(r, name), name


def test_losing_the_platform_in_the_mouth_holds_until_it_is_back_and_the_operator_retreats(tmp_path: Path):
    r, st = make(tmp_path)
    _in_sample(r, st)
    st.kill("platform")
    st.run(lambda: False, 2.0)
    assert r.state == S.FAULT and S.WITHDRAWING.value not in transitions(st)
    assert any("held there" in n for n in notes(st)), notes(st)
    rep = cmd(r, st, Retreat)
    assert not rep.accepted and "platform" in rep.reason, rep.reason
    st.deliver("alive", token(st.node.keys.alive("platform")))
    st.run(lambda: False, 0.1)
    assert cmd(r, st, Retreat).accepted
    assert st.run(lambda: r.state == S.FAULT and not r.ctx.may_be_in_mouth(), 60)
    _check_out_and_never_dragged(r, st)


def test_a_failed_withdrawal_is_not_retried_on_its_own(tmp_path: Path):
    r, st = make(tmp_path)
    _in_sample(r, st)
    orig = st._base

    def refuse(q, c):
        if c.cmd.value == "move" and c.speed_mm_s == r.params.sample.withdraw_speed_mm_s:
            return st._error(q, "out_of_range", "the stage refuses the move")
        return orig(q, c)
    st._base = refuse  # type: ignore[method-assign]
    st.wall_mm = 40.0  # over-force now
    assert st.run(lambda: r.state == S.FAULT and transitions(st)[-2:] == ["withdrawing", "fault"], 60)
    st.run(lambda: False, 2.0)
    assert transitions(st).count("withdrawing") == 1 and r.ctx.may_be_in_mouth()
    (row,) = r.ledger.runs()
    assert "withdrawal failed" in (row.failure_reason or ""), row
    st._base = orig  # type: ignore[method-assign]
    assert cmd(r, st, Retreat).accepted
    assert st.run(lambda: r.state == S.FAULT and not r.ctx.may_be_in_mouth(), 60)


def test_a_retreat_after_the_devices_came_back_is_not_blocked_by_a_stale_unacknowledged_stop(tmp_path: Path):
    """bench/chaos: after the router was killed (or the motors frozen) in the mouth, `retreat` failed within
    1 ms on the stop left unacknowledged from before, so `rearm` was refused for good."""
    r, st = make(tmp_path)
    _in_sample(r, st)
    st.reply_stops = False  # cut off: no device answers the runner's stops
    st.kill("motors")
    st.run(lambda: False, 3.0)
    assert r.state == S.FAULT and r.stops.failed() and r.ctx.may_be_in_mouth(), (r.state, r.last_error)
    # The devices are back: the operator clears them (the escalated e-stop latched them), then retreats.
    st.reply_stops = True
    st.deliver("alive", token(st.node.keys.alive("motors")))
    st.clear()
    st.run(lambda: False, 0.1)
    n_stops = len([q for q in queries(st, "base/cmd") if b'"stop"' in q.payload])
    assert cmd(r, st, Retreat).accepted
    assert st.run(lambda: r.state == S.FAULT and transitions(st)[-2:] == ["withdrawing", "fault"], 60)
    assert "withdrawal failed" not in (r.ledger.runs()[0].failure_reason or ""), r.ledger.runs()[0]
    assert len([q for q in queries(st, "base/cmd") if b'"stop"' in q.payload]) == n_stops + 1  # fresh state
    _check_out_and_never_dragged(r, st)
    assert cmd(r, st, Rearm).accepted


def _clears(st, since: int) -> list[str]:
    out = []
    for q in st.tr.sent[since:]:
        if b'"clear_fault"' in q.payload:
            out.append(q.key.split("/", 1)[1])
        elif q.key.endswith("tool/suction/cmd") and b'"vent"' in q.payload:
            out.append("vent")
    return out


def test_the_operators_clear_and_one_rearm_after_an_estop_let_preflight_vent(tmp_path: Path):
    """bench/chaos: after an e-stop and a re-arm, preflight's vent failed with `estop` on the suction. Only the
    operator clears the latches (`swab rearm`: safety/clear, then the rearm); the runner sends no clear."""
    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB, 60)
    st.estop()  # motors, stage and suction latch; the swab is not in the mouth
    st.run(lambda: False, 1.0)
    assert r.state == S.FAULT and st.s_estop and st.m_status == "estop"
    st.clear()  # the operator released the e-stop and cleared every device (safety/clear)
    rep = cmd(r, st, Rearm)
    assert rep.accepted and "latches" in rep.reason, rep.reason
    n = len(st.tr.sent)
    start(r, st, "S2")
    assert st.run(lambda: r.state in END, 200) and r.state == S.DONE, r.last_error
    assert _clears(st, n)[:1] == ["vent"], _clears(st, n)  # no clear from the runner; preflight's vent first
    assert any(x.startswith("checking the device latches: operator re-armed after estop") for x in notes(st)), \
        notes(st)
    assert not cmd(r, st, Start, sample_id="S3", patient_id="P1").reason.startswith("latched")


def test_latches_fail_preflight_with_one_reason_until_the_operator_clears_them(tmp_path: Path):
    r, st = make(tmp_path)
    st.estop()  # in idle: nothing to fault, but every device latched
    st.run(lambda: False, 0.1)  # their states say so
    n = len(st.tr.sent)
    start(r, st)
    assert st.run(lambda: r.state in END, 60) and r.state == S.FAULT
    assert r.last_error is not None and "latched: motors estop, stage estop, suction estop" in r.last_error
    assert "swab rearm" in r.last_error and "clear_fault" not in "".join(_clears(st, n))
    # A re-arm without the operator's clear: the runner clears nothing, preflight fails on the latch.
    assert cmd(r, st, Rearm).accepted
    start(r, st, "S2")
    assert st.run(lambda: r.state in END, 200) and r.state == S.FAULT
    assert "the motors unlatched" in (r.last_error or "") and "swab rearm" in (r.last_error or ""), r.last_error
    assert _clears(st, n) == [], _clears(st, n)
    st.clear()  # the operator's clear (safety/clear), then the re-arm
    assert cmd(r, st, Rearm).accepted
    start(r, st, "S3")
    assert st.run(lambda: r.state in END, 200) and r.state == S.DONE, r.last_error


# --- R: a restarted runner after an interrupted run ---------------------------------------------------
def _kill_9_and_restart(r, st, tmp_path: Path):
    """The runner dies mid-run (no shutdown); a new one starts on the same ledger and the same station."""
    import time

    r.ledger.interrupt_running(time.time_ns(), "found interrupted at start-up")
    r.ledger.close()
    r2, st2 = make(tmp_path, ledger=Ledger(tmp_path / "ledger.sqlite"))
    for name in ("m_status", "homed", "alpha", "b_status", "station", "offset", "pump", "held", "sealed_slot",
                 "full_slots", "t"):
        setattr(st2, name, getattr(st, name))
    # A motion in flight stopped where it was (the devices' deadman): at rest, holding.
    st2.offset, st2.alpha = st._offset_now(), st._alpha_now()
    st2.b_status = BaseStatus.IDLE if st.b_status == BaseStatus.MOVING else st.b_status
    st2.m_status = "idle" if st.m_status in ("moving", "homing") else st.m_status
    st2.run(lambda: False, 0.2)
    return r2, st2


def test_a_restart_after_a_kill_in_the_mouth_holds_and_retreats_along_the_recorded_axis(tmp_path: Path):
    r, st = make(tmp_path)
    _in_sample(r, st)
    run_id, ref = r.ctx.run_id, r.ctx.patient_ref
    r2, st2 = _kill_9_and_restart(r, st, tmp_path)
    assert r2.state == S.FAULT and r2.snapshot().swab_in_mouth and not transitions(st2).count("withdrawing")
    # The held run is named by its patient's ref from the ledger (the id stays there).
    assert ref and r2.snapshot().patient_ref == ref and f"patient {ref})" in (r2.last_error or "")
    rep = cmd(r2, st2, Start, sample_id="S2", patient_id="P1")
    assert not rep.accepted and run_id in rep.reason and "interrupted during sample" in rep.reason, rep.reason
    assert "P1" not in rep.reason
    assert not cmd(r2, st2, Rearm).accepted
    assert cmd(r2, st2, Retreat).accepted
    assert st2.run(lambda: r2.state == S.FAULT and transitions(st2)[-2:] == ["withdrawing", "fault"], 60)
    _check_out_and_never_dragged(r2, st2)
    row = r2.ledger.get(run_id)
    assert row is not None and row.outcome == "interrupted" and row.swab_out_ns is not None, row
    assert "withdrawn after the restart" in (row.failure_reason or ""), row
    assert cmd(r2, st2, Rearm).accepted
    start(r2, st2, "S2")
    r2.ledger.close()


def test_a_restart_with_no_recorded_axis_refuses_retreat_and_takes_the_operators_confirmation(tmp_path: Path):
    from services.interfaces.task import ClearSwab

    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.GO_TO_PATIENT, 120)
    assert r.ctx.mouth is None
    run_id = r.ctx.run_id
    r2, st2 = _kill_9_and_restart(r, st, tmp_path)
    assert r2.state == S.FAULT and r2.snapshot().swab_in_mouth
    assert not cmd(r2, st2, Start, sample_id="S2", patient_id="P1").accepted
    rep = cmd(r2, st2, Retreat)
    assert not rep.accepted and "cannot be reconstructed" in rep.reason, rep.reason
    rep = cmd(r2, st2, ClearSwab, confirmation="checked by Dr A: swab out, patient fine")
    assert rep.accepted, rep.reason
    assert not r2.snapshot().swab_in_mouth
    row = r2.ledger.get(run_id)
    assert row is not None and row.swab_out_ns is not None and "checked by Dr A" in (row.failure_reason or "")
    assert not cmd(r2, st2, ClearSwab, confirmation="again").accepted  # only in that situation
    assert cmd(r2, st2, Rearm).accepted
    start(r2, st2, "S2")
    r2.ledger.close()
    # A third runner: the confirmed row no longer holds anything.
    r3, _ = make(tmp_path, ledger=Ledger(tmp_path / "ledger.sqlite"))
    assert r3.state == S.IDLE
    r3.ledger.close()


def test_clear_swab_counts_only_after_a_restart(tmp_path: Path):
    from services.interfaces.task import ClearSwab

    r, st = make(tmp_path)
    _in_sample(r, st)
    st.estop()
    assert r.state == S.FAULT and r.ctx.may_be_in_mouth()
    assert not cmd(r, st, ClearSwab, confirmation="it is out").accepted
