"""The task runner's machinery in-process on the fake station: bugs end in a safe stop, stops are acknowledged,
the heartbeat follows the dispatcher, stamps are windowed, fault reasons are true, the ledger never lies."""

from __future__ import annotations

import contextlib
import logging
import sqlite3
import tempfile
import threading
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from services.interfaces import motors as mm
from services.interfaces.platform import BaseCmd, BaseRequest
from services.interfaces.safety import EStop, Heartbeat
from services.interfaces.task import Confirm, Pause, Rearm, Resume, Start
from services.interfaces.task import TaskStateName as S
from services.task import moves as mv
from services.task.config import TaskParams
from services.task.heartbeat import HeartbeatThread, Liveness
from services.task.ledger import Ledger
from services.task.ops import Query, StepFailed, Until
from services.task.steps import make_step

from .task_fakes import FakeNode, sample, token
from .task_station import cmd, make, notes, queries, start, transitions
from .test_task_machine import GATED


# --- A: a bug in step code, whatever resumed it, ends in the same safe stop as a fault ----------------
def _buggy(path: str):
    from services.interfaces.platform import BaseReply

    def bug(r):
        if path == "start":
            raise RuntimeError("bug on the first resume")
        if path == "reply":
            yield from mv.tool_pose(r, r.alpha_cmd, False)
        elif path == "input":
            yield from mv.wait_input(r, "force_hist", "a force reading", 5.0, after=True)
        elif path == "timeout":
            with contextlib.suppress(StepFailed):
                yield Until(lambda w: None, 0.5, "something that never comes")
        elif path == "confirm":
            r.gate.open()
            yield Until(lambda w: r.gate.confirmed or None, 300.0, "the operator")
        elif path == "resume":
            yield Until(lambda w: w.paused or None, 60.0, "the pause")
            bad = BaseRequest(id=r.next_id(), stamp_ns=1, seq=0, cmd=BaseCmd.MOVE, client="task",
                              delta_mm=[float("nan"), 0.0, 0.0], wait=True)
            yield Query(r.keys.base_cmd, bad, BaseReply, 5.0, motion=True)  # held by the pause, sent on resume
        raise RuntimeError(f"bug after {path}")

    where = {"start": S.PREFLIGHT, "confirm": S.GO_TO_PATIENT}.get(path, S.PICK_SWAB)

    def steps(r, state):
        return bug(r) if state == where else make_step(r, state)
    return steps, where


@pytest.mark.parametrize("path", ["start", "reply", "input", "timeout", "confirm", "resume"])
def test_a_bug_in_a_step_ends_in_a_safe_stop_on_every_path(tmp_path: Path, path: str):
    steps, where = _buggy(path)
    r, st = make(tmp_path, steps=steps)
    start(r, st)
    assert st.run(lambda: r.state in (where, S.FAULT), 120)
    n_sent = len(st.tr.sent)
    if path == "confirm":
        assert st.run(lambda: r.ctx.gate.waiting, 5)
        assert cmd(r, st, Confirm).accepted
    elif path == "resume":
        assert cmd(r, st, Pause).accepted
        st.run(lambda: r.engine.held is not None, 5)
        assert r.engine.held is not None
        assert cmd(r, st, Resume).accepted
    assert st.run(lambda: r.state == S.FAULT and r.stops.settled(), 10), (r.state, transitions(st))
    want = {"start": "bug on the first resume", "resume": "CodecError"}.get(path, f"bug after {path}")
    assert r.cause is not None and r.cause.kind == "bug" and want in r.cause.reason, r.cause
    stops = [q for q in st.tr.sent[n_sent if path != "start" else 0:] if b'"stop"' in q.payload]
    assert {q.key.rsplit("/", 2)[-2] for q in stops} == {"motors", "base"}, [q.key for q in st.tr.sent[n_sent:]]
    assert not r.stops.failed() and len(r.stops.ack_stamps()) == 2
    (row,) = r.ledger.runs()
    assert row.outcome == "fault" and "internal error in step" in (row.failure_reason or "")
    assert not cmd(r, st, Start, sample_id="S2", patient_id="P1").accepted  # re-arm required
    assert cmd(r, st, Rearm).accepted


def test_dead_code_is_gone():
    import services.task.moves as moves
    import services.task.runner as runner

    assert not hasattr(moves, "move_tool") and not hasattr(runner.Runner, "_stamp")
    r, _ = make(Path(tempfile.mkdtemp()))
    assert r.motion_log.maxlen is not None  # a bounded test hook, not a list growing for ever


# --- B: the heartbeat beats only while the dispatcher turns ---------------------------------------
def test_heartbeat_stops_when_the_dispatcher_stalls():
    node = FakeNode()
    live = Liveness()
    hb = HeartbeatThread(node.keys, node.publish, node.seq, live, period_s=0.02, stall_s=0.3)
    hb.start()
    try:
        with hb.ticked:
            # Turning: a beat every period.
            while hb.beats < 10:
                live.turn()
                assert hb.ticked.wait(1.0), "the heartbeat thread does not run"
            assert not hb.silent
            # Stalled (no more turns): silent after stall_s, and no beat from then on.
            assert hb.ticked.wait_for(lambda: hb.silent, 2.0), "the heartbeat kept beating for a stalled dispatcher"
            n = hb.beats
            for _ in range(5):
                hb.ticked.wait(1.0)
            assert hb.beats == n, "a beat while stalled"
            live.turn()
            assert hb.ticked.wait_for(lambda: hb.beats > n, 1.0), "no beat once the dispatcher turned again"
        beats = [m for k, m in node.published if k.endswith("safety/heartbeat")]
        assert beats and all(isinstance(b, Heartbeat) and b.client == "task" for b in beats)
        assert [b.seq for b in beats] == sorted(b.seq for b in beats)
    finally:
        hb.close()


def test_runner_heartbeat_falls_silent_when_a_step_freezes_the_dispatcher(tmp_path: Path):
    from services.task.runner import Runner

    from .test_task_machine import PARAMS

    armed, release = threading.Event(), threading.Event()

    def frozen(r, state):
        def g():
            yield Until(lambda w: (release.wait(5.0) if armed.is_set() else None) and None, 30.0, "a stuck check")
        return g()

    node = FakeNode()
    r = Runner(node, Ledger(tmp_path / "l.sqlite"), PARAMS, frozen, cfg=TaskParams(clock="sim"),
               transport=lambda *a: None)
    assert r.command(Start(id="s", stamp_ns=1, seq=0, sample_id="S", patient_id="P")).accepted
    stop = threading.Event()
    t = threading.Thread(target=r.run, args=(stop,), daemon=True)
    t.start()
    try:
        for _ in range(200):  # the heartbeat thread exists once run() started
            if r.heartbeat is not None:
                break
            stop.wait(0.01)
        hb = r.heartbeat
        assert hb is not None
        with hb.ticked:
            assert hb.ticked.wait_for(lambda: hb.beats > 3, 2.0)
            armed.set()
            node._enqueue("force", sample(node.keys.tool_force, msgspec.json.encode(
                {"stamp_ns": 2, "seq": 0, "force_n": 0.0})))
            assert hb.ticked.wait_for(lambda: hb.silent, 3.0), "beats went on while the dispatcher was frozen"
            n = hb.beats
            release.set()
            assert hb.ticked.wait_for(lambda: hb.beats > n, 3.0), "no beats once the dispatcher turned again"
    finally:
        release.set()
        stop.set()
        t.join(5)


# --- C: stops are acknowledged, retried once, then escalated to the e-stop ------------------------
def test_stops_are_acknowledged_with_the_measured_state(tmp_path: Path):
    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB and st.b_motion is not None, 60)
    st.kill("vision")
    assert st.run(lambda: r.state == S.FAULT and r.stops.settled(), 5)
    acks = [n for n in notes(st) if "stop acknowledged" in n]
    assert any(n.startswith("arm stop acknowledged") for n in acks), acks
    assert any(n.startswith("stage stop acknowledged") and "offset" in n for n in acks), acks
    base_stop = next(q for q in queries(st, "base/cmd") if b'"stop"' in q.payload)
    assert base_stop.msg(BaseRequest).client == "task"
    assert not [m for k, m in st.node.published if k.endswith("safety/estop")]


def test_an_unacknowledged_stop_is_retried_once_then_the_estop_goes_out(tmp_path: Path):
    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB, 60)
    st.reply_stops = False
    st.kill("vision")
    assert st.run(lambda: r.stops.settled(), 5)
    arm_stops = [q for q in queries(st, "motors/cmd") if b'"stop"' in q.payload]
    assert len(arm_stops) == 2  # the stop and one retry
    estops = [m for k, m in st.node.published if k.endswith("safety/estop")]
    assert estops and all(isinstance(e, EStop) and e.source == "task" for e in estops)
    assert {"arm", "stage"} <= {e.reason.split(" ")[0] for e in estops}, [e.reason for e in estops]
    assert r.state == S.FAULT and sorted(d for d, _ in [f.split(":", 1) for f in r.stops.failed()]) == ["arm", "stage"]
    (row,) = r.ledger.runs()
    assert "did not acknowledge the stop" in (row.failure_reason or ""), row
    assert any("e-stop published" in n for n in notes(st))


# --- G: the stamp window ----------------------------------------------------------------------------
@pytest.mark.parametrize("clock", ["wall", "sim"])
def test_a_stamp_at_the_end_of_time_moves_nothing_and_runs_go_on(tmp_path: Path, clock: str):
    holder = []
    r, st = make(tmp_path, cfg=TaskParams(clock=clock, past_s=30.0, future_s=0.5))
    holder.append(st)
    r.window._wall = lambda: holder[0].t  # this host's wall clock is the station's
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB, 60)
    before = r.world.now_ns()
    bad = mm.MotorState(stamp_ns=2**63 - 1, seq=0, status=mm.MotorStatus.IDLE, homed=True, enabled=True,
                        motors=[mm.MotorReading(name=f"m{i}", cable=f"c{i}", position_steps=0, cable_mm=1.0,
                                                velocity_mm_s=0.0, target_mm=1.0, following_error_mm=0.0)
                                for i in range(8)])
    st.deliver("motors_state", sample(st.node.keys.motors_state, bad))
    st.drain()
    assert r.world.now_ns() < before + 10**9 and r.window.rejected == 1
    assert st.run(lambda: r.state in (S.DONE, S.FAULT, S.IDLE), 200) and r.state == S.DONE, r.last_error
    start(r, st, "S2")  # and the next run works too
    assert st.run(lambda: r.state in (S.DONE, S.FAULT, S.IDLE), 200) and r.state == S.DONE, r.last_error


def test_bad_samples_are_logged_throttled_with_a_count(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    r, st = make(tmp_path)
    st.step()  # the window is anchored by a good sample
    caplog.set_level(logging.ERROR)
    for _ in range(200):
        st.deliver("force", sample(st.node.keys.tool_force, b'{"stamp_ns": -1}'))
        st.deliver("force", sample(st.node.keys.tool_force, msgspec.json.encode(
            {"stamp_ns": st.t + 10**12, "seq": 0, "force_n": 0.0})))
    st.drain()
    lines = [rec.getMessage() for rec in caplog.records]
    assert 1 <= len([m for m in lines if "bad force sample" in m]) <= 2, lines
    assert 1 <= len([m for m in lines if "outside the window" in m]) <= 2, lines
    assert any("(1 so far)" in m for m in lines) and r.window.rejected == 200


# --- H: true fault reasons, a truthful ledger -------------------------------------------------------
def test_a_query_that_ends_at_once_is_not_called_a_timeout(tmp_path: Path):
    """Zenoh ends a query at once when nothing serves its key: that was reported as 'no reply within 60 s'."""
    r, st = make(tmp_path)
    start(r, st)
    st.run(lambda: r.state == S.PICK_SWAB, 60)
    orig = st._base

    def nobody(q, c):
        if c.cmd == BaseCmd.GOTO:
            q.on_end()  # no reply: the query ended
        else:
            orig(q, c)
    st._base = nobody  # type: ignore[method-assign]
    assert st.run(lambda: r.state in (S.ABORTING, S.FAULT), 10)
    assert "nothing serves it" in (r.last_error or "") and "within 60" not in (r.last_error or ""), r.last_error


@pytest.mark.parametrize(("lost", "connected", "reason"), [
    (["vision"], True, "required service lost: vision"),
    (["kinematics", "motors", "vision", "platform", "sim"], True, "lost the bus"),
    (["kinematics", "motors", "vision", "platform", "sim"], False, "lost the router"),
])
def test_losing_the_bus_is_reported_as_such(tmp_path: Path, lost: list[str], connected: bool, reason: str):
    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB, 60)
    st.node.connected = connected
    for name in lost:  # in the order the tokens happen to be processed: kinematics first
        st.deliver("alive", token(st.node.keys.alive(name), False))
    st.drain()
    assert st.run(lambda: r.state == S.FAULT, 1)
    assert (r.last_error or "").startswith(reason), r.last_error
    assert [q for q in queries(st, "motors/cmd") if b'"stop"' in q.payload]


def test_a_wait_times_out_from_when_it_started_not_from_an_old_mark(tmp_path: Path):
    """The confirmation gate leaves the mark minutes behind: the abort's waits still get their full time."""
    r, st = make(tmp_path, params=GATED)
    start(r, st)
    assert st.run(lambda: r.ctx.gate.waiting, 120)
    st.run(lambda: False, 30.0)  # the operator takes 30 s
    from services.interfaces.task import Abort

    assert cmd(r, st, Abort).accepted
    assert st.run(lambda: r.state in (S.IDLE, S.FAULT), 60) and r.state == S.IDLE, r.last_error


def test_rows_left_running_by_a_crash_are_marked_interrupted(tmp_path: Path):
    lg = Ledger(tmp_path / "l.sqlite")
    lg.start("r1", "S1", "P1", "nucleic-acid", 1)
    lg.step("r1", "sample", 2)
    lg.start("r2", "S2", "P1", "nucleic-acid", 3)
    lg.finish("r2", "success", 4)
    assert lg.interrupt_running(5, "found at start-up") == ["r1"]
    with sqlite3.connect(tmp_path / "l.sqlite") as db:
        rows = dict(db.execute("SELECT run_id, outcome || ' ' || COALESCE(failure_reason, '') FROM runs").fetchall())
    assert rows["r1"].startswith("interrupted the task runner stopped during step sample (found at start-up)")
    assert rows["r2"] == "success "
    lg.close()


def test_measured_insertion_and_mouth_geometry(tmp_path: Path):
    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.SAMPLE and st.depth_mm() > 30, 120)
    assert r.ctx.insertion_mm() == pytest.approx(st.depth_mm(), abs=1.0)
    assert r.ctx.may_be_in_mouth()
    np.testing.assert_allclose(r.ctx.mouth.axis, [0, 0, 1], atol=1e-9)


# --- H: the histories are bounded by age, never below the running run's mark ------------------------
def test_history_drops_inputs_by_age_but_keeps_all_since_the_hold():
    from services.task.world import History

    class M(msgspec.Struct):
        stamp_ns: int

    now, hold = [0], [None]
    h = History(100, keep_ns=10, now_ns=lambda: now[0], hold=lambda: hold[0])
    for t in range(50):
        now[0] = t
        h.append(M(t))
    assert [m.stamp_ns for m in h] == list(range(39, 50))  # stamped within 10 of the clock
    hold[0] = 42
    for t in range(50, 80):
        now[0] = t
        h.append(M(t))
    assert h[0].stamp_ns == 42 and len(h) == 80 - 42  # a run's mark holds every input since it
    hold[0] = None
    now[0] = 1000
    h.append(M(1000))
    assert [m.stamp_ns for m in h] == [1000]  # never empty: the newest stays
    capped = History(5, keep_ns=10**9, now_ns=lambda: 0)
    for t in range(9):
        capped.append(M(t))
    assert [m.stamp_ns for m in capped] == [4, 5, 6, 7, 8]  # and the count bound as before


def _run_log(tmp_path: Path, history_s: float) -> tuple[list[str], list[tuple[str, bytes]], Any]:
    r, st = make(tmp_path, cfg=TaskParams(clock="sim", history_s=history_s))
    start(r, st)
    assert st.run(lambda: r.state in (S.DONE, S.FAULT, S.IDLE), 200) and r.state == S.DONE, r.last_error
    sent = [(q.key, q.payload) for q in st.tr.sent]
    return transitions(st), sent, (r, st)


def test_no_wait_needs_an_input_older_than_its_mark(tmp_path: Path):
    """A run whose histories keep only what the mark holds (history_s a microsecond) sends exactly the same
    commands and queries, with the same stamps, and makes the same transitions as one with the default
    bound: no wait ever picked an input that the age bound drops."""
    a = _run_log(tmp_path / "a", 5.0)
    b = _run_log(tmp_path / "b", 1e-6)
    assert a[0] == b[0] and a[0][-1] == "done"
    assert len(a[1]) == len(b[1]) > 20 and a[1] == b[1]


def test_histories_stay_bounded_between_runs(tmp_path: Path):
    """After a run and 20 s of inputs at 50 Hz, each history holds about history_s (5 s) of them."""
    _, _, (r, st) = _run_log(tmp_path, 5.0)
    st.run(lambda: False, 20.0)
    w = r.world
    for h in (w.motors_hist, w.kin_hist, w.base_hist, w.suction_hist, w.force_hist):
        assert 0 < len(h) <= 5.0 * 50 + 2, len(h)
    assert all(len(h) <= 5.0 * 50 + 2 for h in w.detections.values())
