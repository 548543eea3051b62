"""The whole procedure in simulation, every service in its own process over Zenoh, and its fault paths."""

from __future__ import annotations

import sqlite3
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from services.common.keys import Keys
from services.interfaces.task import TaskStateName as S

from .stack_util import config_dir, start_run, watched_stack

pytestmark = pytest.mark.integration

NOMINAL = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release",
           "home", "done"]


def _ledger(tmp: Path) -> list[tuple]:
    with sqlite3.connect(tmp / "ledger.sqlite") as db:
        return db.execute("SELECT sample_id, tube_id, outcome, failure_reason, step FROM runs ORDER BY start_ns"
                          ).fetchall()


@pytest.fixture
def stack(tmp_path: Path, request: pytest.FixtureRequest):
    overrides = dict(getattr(request, "param", {}))
    services = overrides.pop("_services", ["sim", "platform", "kinematics", "motors", "vision", "task"])
    extra = {k: [a.replace("{tmp}", str(tmp_path)) for a in v] for k, v in overrides.pop("_extra", {}).items()}
    cfg = config_dir(tmp_path, overrides, services=services)
    with watched_stack(cfg, tmp_path / "logs", extra) as (_, st, session, watch):
        yield st, session, watch


RRD = "{tmp}/monitor.rrd"


@pytest.mark.parametrize("stack", [{
    "_services": ["sim", "platform", "kinematics", "motors", "vision", "task", "monitor"],
    "_extra": {"monitor": ["--save", RRD, "--no-serve", "--no-spawn", "--recording-id", "nominal"]},
}], indirect=True)
def test_two_runs_in_a_row_end_to_end(stack, tmp_path: Path):
    """The whole procedure twice on one stack: the second run takes the next swab (slot 1) and tube (t2)."""
    st, session, watch = stack
    keys = Keys("swab")
    t_start = time.monotonic()
    start_run(session, keys)
    watch.wait(lambda: watch.reached(S.DONE) or watch.reached(S.FAULT) or watch.reached(S.IDLE), 240, "the run to end")
    assert watch.transitions() == NOMINAL, (watch.transitions(), watch.last_error())
    assert any("break detected" in e.reason for e in watch.events if e.kind == "note")
    n = len(watch.transitions())
    rep = start_run(session, keys, "S2")
    assert rep.state.slots_full == [1, 2, 3] and rep.state.tubes_free == ["t2", "t3", "t4"], rep.state
    watch.wait(lambda: watch.transitions()[-1:] in (["done"], ["fault"], ["idle"]) and len(watch.transitions()) > n,
               240, "the second run to end")
    assert watch.transitions()[n:] == NOMINAL, (watch.transitions()[n:], watch.last_error())
    assert _ledger(tmp_path) == [("S1", "t1", "success", None, "home"), ("S2", "t2", "success", None, "home")]
    # The monitor's recording of the run, read back (it is flushed when the monitor stops).
    runs_s = time.monotonic() - t_start
    assert st.procs["monitor"].stop() == 0
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(RRD.replace("{tmp}", str(tmp_path))).stream().to_chunks():
        rows[str(chunk.entity_path).lstrip("/")] = rows.get(str(chunk.entity_path).lstrip("/"), 0) + chunk.num_rows
    # The body (sheets, connectors) is redrawn at most 15 Hz (configs/monitor.toml), while the arm moves: a few
    # seconds per run now that its survey moves overlap the transfers; the rest at its stream's rate,
    # as thinned by configs/monitor.toml (kinematics 20 Hz: 130 body and 240 tool rows seen for the two runs).
    # The plots of the motors, force and suction: at least one row per 1 / rest_hz at rest (within the
    # rest tolerance of the sensor noise), more while they change, never above the stream's ceilings (the
    # monitor's ingress rate and max_rate_hz; motors' idle_state_hz at rest), so over the two runs at least
    # half (a loaded machine, the first seconds) of the slowest of those rates times their duration (with
    # rest_hz 1 and motors, force, suction thinned to 5-10 Hz: 105 cable, 63 force, 56 suction rows seen).
    from services.monitor.config import load_config

    mon = load_config(str(tmp_path / "configs" / "monitor.toml")).monitor
    idle_hz = tomllib.loads((tmp_path / "configs" / "motors.toml").read_text())["motors"]["idle_state_hz"]

    def floor(stream: str, *ceilings: float) -> int:
        hz = min(r for r in (mon.rest_hz, mon.rates.get(stream, 0.0), mon.max_rate_hz, *ceilings) if r > 0)
        return int(0.5 * hz * runs_s)

    motor_rows, force_rows, suction_rows = (floor("motors/state", idle_hz), floor("tool/force"),
                                            floor("tool/suction/state"))
    assert min(motor_rows, force_rows, suction_rows) >= 10, (runs_s, motor_rows, force_rows, suction_rows)
    for entity, least in {"world/robot/sheets": 100, "world/robot/connectors": 100, "world/robot/tool": 150,
                          "plots/cable_mm": motor_rows, "plots/following_error_mm": motor_rows,
                          "plots/force/tip_n": force_rows, "plots/suction/pressure_kpa": suction_rows,
                          "world/robot/tip/camera/image": 50,
                          "world/robot/tip/camera/detections": 20, "world/robot/fiducials": 20,
                          "task/state": 10, "task/events": 50, "world/station/holder": 1,
                          "world/station/rack/tubes": 1, "world/station/patient": 1}.items():
        assert rows.get(entity, 0) >= least, (entity, rows.get(entity), sorted(rows))


def _cmd(session, keys, cls, **kw):
    import time
    import uuid

    from services.common.bus import request
    from services.interfaces.task import TaskReply

    return request(session, keys.task_cmd, cls(id=f"t-{uuid.uuid4().hex[:8]}", stamp_ns=time.time_ns(), seq=0, **kw),
                   TaskReply)


def _end(watch, timeout_s: float = 120):
    """Wait for the transition that ends the run, then for a task state that reports it.

    State and events travel on two keys, so either may arrive first: wait for both.
    """
    def ended():
        t = watch.transitions()
        return "preflight" in t and t[-1] in ("done", "fault", "idle") and watch.states \
            and watch.states[-1].state.value == t[-1]

    watch.wait(ended, timeout_s, "the run to end")
    return watch.states[-1]


def _notes(watch) -> list[str]:
    return [e.reason for e in watch.events if e.kind == "note"]


@pytest.mark.parametrize("stack", [{"sim.toml": {"sim": {"seal_failures": 1}}}], indirect=True)
def test_seal_fails_once_then_holds(stack, tmp_path: Path):
    from services.interfaces.task import Abort

    _, session, watch = stack
    keys = Keys("swab")
    start_run(session, keys)
    watch.wait(lambda: watch.reached(S.GO_TO_PATIENT) or watch.reached(S.ABORTING), 120, "the swab to be picked")
    assert watch.reached(S.GO_TO_PATIENT), watch.last_error()
    assert any("seal failed, re-grasping (attempt 2)" in n for n in _notes(watch)), _notes(watch)
    assert _cmd(session, keys, Abort, reason="test done").accepted
    assert _end(watch).state == S.IDLE


@pytest.mark.parametrize("stack", [{"sim.toml": {"sim": {"seal_failures": 100}}}], indirect=True)
def test_seal_always_fails_aborts(stack, tmp_path: Path):
    _, session, watch = stack
    start_run(session, Keys("swab"))
    last = _end(watch)
    assert watch.transitions() == ["preflight", "pick_swab", "aborting", "idle"], watch.transitions()
    assert "seal_failed" in (last.last_error or "")
    assert sum("re-grasping" in n for n in _notes(watch)) == 2  # the configured retries
    (row,) = _ledger(tmp_path)
    assert row[2] == "aborted" and "seal_failed" in row[3]


# The patient sits 15 mm closer than the procedure assumes, on a very stiff wall: the guarded insertion's stop
# comes one sensor period and one stage cycle after first contact, too late at 10 N/mm (0.2 mm past the window's
# floor is the limit): the force passes the limit during the fast part.
@pytest.mark.parametrize("stack", [{"station.toml": {"patient": {"stiffness_n_per_mm": 10.0}},
                                    "procedure.toml": {"sample": {"nominal_depth_mm": 115.0}}}], indirect=True)
def test_over_force_in_the_throat_withdraws_without_contact(stack, tmp_path: Path):
    """A fault during sampling: stop, then the slow withdrawal along the measured axis, with no collision."""
    import numpy as np

    from services.common.messages import decode
    from services.interfaces.sim import WorldState
    from services.station.station import load_station

    _, session, watch = stack
    worlds: list[WorldState] = []
    sub = session.declare_subscriber(Keys("swab").sim_world, lambda s: worlds.append(decode(s.payload.to_bytes(),
                                                                                          WorldState)))
    try:
        start_run(session, Keys("swab"))
        watch.wait(lambda: watch.reached(S.SAMPLE), 120, "sampling")
        at_sample = worlds[-1].collisions
        last = _end(watch, 120)
        watch.wait(lambda: watch.transitions()[-2:] == ["withdrawing", "fault"], 60, "the withdrawal")
        n = len(worlds)
        watch.wait(lambda: len(worlds) > n + 5, 5, "the world after the withdrawal")
    finally:
        sub.undeclare()
    assert watch.transitions()[-4:] == ["sample", "fault", "withdrawing", "fault"], watch.transitions()
    assert "over-force" in (last.last_error or "")
    # No collision in the mouth, on the way in or out (the simulator counts bite block, oral cavity, face).
    assert worlds[-1].collisions == at_sample, (worlds[-1].collisions, worlds[-1].last_collision)
    # The swab is still held, its tip in front of the bite block (patient frame x < 0: outside the mouth).
    held = [s for s in worlds[-1].swabs if s.status == "held"]
    assert len(held) == 1
    patient = load_station(tmp_path / "configs/station.toml").patient
    tip = np.reshape(held[0].pose_world, (4, 4)) @ np.array([0.0, 0.0, held[0].length_mm, 1.0])
    assert (np.linalg.inv(patient) @ tip)[0] < 0.0
    assert not watch.states[-1].swab_in_mouth
    (row,) = _ledger(tmp_path)
    assert row[2] == "fault" and "over-force" in row[3] and "withdrawn" in row[3], row
    assert any(n.startswith("withdrawing: measured insertion") for n in _notes(watch))


def test_service_killed_mid_step_stops_safely(stack, tmp_path: Path):
    st, session, watch = stack
    keys = Keys("swab")
    start_run(session, keys)
    watch.wait(lambda: any(e.kind == "command" and e.trigger == "Trajectory" for e in watch.events), 60,
               "a motion in pick_swab")
    st.procs["vision"].kill()
    last = _end(watch, 30)
    assert last.state == S.FAULT and "required service lost: vision" in (last.last_error or "")
    assert any(e.kind == "command" and e.trigger == "Stop" for e in watch.events)
    # Nothing moves on its own afterwards: a start is refused until the operator re-arms.
    from services.interfaces.task import Start

    assert not _cmd(session, keys, Start, sample_id="S2", patient_id="P1").accepted
    del st.procs["vision"]  # killed on purpose: its exit code is not a failure


def test_estop_faults_and_latches(stack, tmp_path: Path):
    import threading
    import time

    from services.common.messages import decode, encode
    from services.interfaces.motors import MotorState, MotorStatus
    from services.interfaces.safety import EStop

    _, session, watch = stack
    keys = Keys("swab")
    start_run(session, keys)
    watch.wait(lambda: watch.reached(S.GO_TO_PATIENT), 120, "go_to_patient")
    seen = threading.Event()
    states: list[MotorState] = []

    def on_state(s) -> None:
        ms = decode(s.payload.to_bytes(), MotorState)
        if ms.status == MotorStatus.ESTOP:
            states.append(ms)
            seen.set()

    sub = session.declare_subscriber(keys.motors_state, on_state)
    try:
        session.put(keys.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=0, source="test")))
        last = _end(watch, 30)
        assert last.state == S.FAULT and "e-stop" in (last.last_error or ""), last
        assert seen.wait(5), "motors did not report estop"
        assert all(m.velocity_mm_s == 0.0 for m in states[0].motors)
    finally:
        sub.undeclare()


def test_pause_holds_after_the_segment_and_resume_continues(stack, tmp_path: Path):
    import threading

    from services.common.messages import decode
    from services.interfaces.motors import MotorEvent
    from services.interfaces.task import Abort, Pause, Resume

    _, session, watch = stack
    keys = Keys("swab")
    done: list[MotorEvent] = []
    got = threading.Event()

    def on_ev(s) -> None:
        ev = decode(s.payload.to_bytes(), MotorEvent)
        if ev.kind == "done":
            done.append(ev)
            got.set()

    sub = session.declare_subscriber(keys.motors_events, on_ev)
    try:
        start_run(session, keys)

        def trajectories() -> list:
            return [e for e in watch.events if e.kind == "command" and e.trigger == "Trajectory"]

        watch.wait(lambda: len(trajectories()) >= 1, 60, "the first arm motion")
        assert _cmd(session, keys, Pause).accepted
        n_sent = len(trajectories())
        assert got.wait(30), "the running segment did not finish"
        # Held: no further arm or base motion while paused (an event that must not come; bounded wait).
        moved = watch._cv
        with moved:
            moved.wait_for(lambda: len(trajectories()) > n_sent, timeout=2.0)
        assert len(trajectories()) == n_sent and watch.states[-1].paused
        assert _cmd(session, keys, Resume).accepted
        watch.wait(lambda: watch.reached(S.GO_TO_PATIENT), 120, "the run to go on after resume")
        assert _cmd(session, keys, Abort).accepted
        assert _end(watch).state == S.IDLE
    finally:
        sub.undeclare()


def _moves(watch) -> list[tuple[str, dict, dict]]:
    """(state, request, reply) of every stage motion the runner sent, from task/events."""
    import json

    state, sent, out = "", {}, []
    for e in watch.events:
        if e.kind == "transition" and e.dest is not None:
            state = e.dest.value
        elif e.kind == "command" and e.key.endswith("base/cmd"):
            if e.request:
                req = json.loads(e.request)
                sent[req["id"]] = (state, req)
            elif e.reply:
                rep = json.loads(e.reply)
                if rep.get("id") in sent:
                    st_, req = sent.pop(rep["id"])
                    if req["cmd"] in ("move", "path", "goto"):
                        out.append((st_, req, rep))
    return out


def test_contact_at_contact_speed_while_arm_and_stage_move_together(tmp_path: Path):
    """The stage as measured (base/state) enters each contact zone at the contact speed: the last
    contact_mm + press_mm onto the handle, the rim crossing and the last settle_mm into the tube, and never
    faster than the base speed at the patient; meanwhile arm and stage do move together (each arrival)."""
    import threading

    from services.common.bus import BusConfig, open_session
    from services.common.messages import decode
    from services.interfaces.motors import MotorState, MotorStatus
    from services.interfaces.platform import BaseState
    from services.task.config import load_procedure

    cfg = config_dir(tmp_path, {}, services=["sim", "platform", "kinematics", "motors", "vision", "task"])
    p = load_procedure(str(cfg / "procedure.toml"))
    m = p.motion
    keys = Keys("swab")
    base: list[BaseState] = []
    arm_moving: list[int] = []
    lock = threading.Lock()

    def on_base(s):
        with lock:
            base.append(decode(s.payload.to_bytes(), BaseState))

    def on_motors(s):
        ms = decode(s.payload.to_bytes(), MotorState)
        if ms.status == MotorStatus.MOVING:
            with lock:
                arm_moving.append(ms.stamp_ns)

    with watched_stack(cfg, tmp_path / "logs") as (ep, _, session, watch):
        rec = open_session(BusConfig(connect=[ep]))
        subs = [rec.declare_subscriber(keys.base_state, on_base), rec.declare_subscriber(keys.motors_state, on_motors)]
        try:
            start_run(session, keys)
            state = _end(watch, 240)
        finally:
            for s in subs:
                s.undeclare()
            rec.close()
    assert state.state == S.DONE, (watch.transitions(), watch.last_error())
    moves = _moves(watch)
    with lock:
        states = sorted(base, key=lambda b: b.stamp_ns)
        arm = sorted(arm_moving)

    def speeds_near_end(st_: str, cmd: str, k: int, lo_mm: float, hi_mm: float) -> list[float]:
        """|v| of base/state samples during the k-th `cmd` of state `st_` whose remaining travel to the
        motion's end lies in [lo_mm, hi_mm] (the motion's last segments are along one axis)."""
        mv = [x for x in moves if x[0] == st_ and x[1]["cmd"] == cmd][k]
        end = np.asarray(mv[2]["offset_mm"])
        t1 = mv[2]["stamp_ns"]
        t0 = t1 - int((mv[2]["duration_s"] + 0.5) * 1e9)
        out = [float(np.linalg.norm(b.velocity_mm_s)) for b in states if t0 <= b.stamp_ns <= t1 and b.moving
               and lo_mm <= np.linalg.norm(np.asarray(b.offset_mm) - end) <= hi_mm]
        assert out, (st_, cmd, k, lo_mm, hi_mm)
        return out

    tol = 1.02  # the measured speed is a finite difference of rounded positions
    pk, tp = p.pick, p.into_tube
    onto_handle = speeds_near_end("pick_swab", "path", 0, 0.0, pk.contact_mm + pk.press_mm - 0.3)
    assert max(onto_handle) <= m.slow_speed_mm_s * tol
    assert max(speeds_near_end("into_tube", "path", 0, 0.0, tp.settle_mm - 0.3)) <= m.slow_speed_mm_s * tol
    rim = speeds_near_end("into_tube", "path", 0, tp.depth_mm - tp.contact_mm + 0.3, tp.depth_mm + tp.contact_mm - 0.3)
    assert max(rim) <= m.slow_speed_mm_s * tol
    # The cuts are real: the same motions run faster where nothing is in contact.
    assert max(speeds_near_end("into_tube", "path", 0, tp.settle_mm + 5.0, tp.depth_mm - tp.contact_mm - 5.0)) \
        > m.slow_speed_mm_s * 1.5
    # Near the patient: never above the base speed (the arrival's transfer ends before the placement).
    began = {e.dest.value: e.stamp_ns for e in watch.events if e.kind == "transition" and e.dest is not None}
    for st_ in ("sample", "retract"):
        for _, _, rep in (x for x in moves if x[0] == st_):
            t1 = rep["stamp_ns"]
            # A guarded path stopped at first contact replies with its planned duration: the window starts
            # no earlier than the state (before it, the transfer to the patient ran at its own speed).
            t0 = max(t1 - int(rep["duration_s"] * 1e9), began[st_])
            v = [float(np.linalg.norm(b.velocity_mm_s)) for b in states if t0 <= b.stamp_ns <= t1]
            assert max(v, default=0.0) <= m.base_speed_mm_s * tol, (st_, max(v))
    # Arm and stage together: a motor state of a moving arm inside each arrival's transfer.
    for st_ in ("pick_swab", "go_to_patient", "into_tube", "home"):
        _, _, rep = next(x for x in moves if x[0] == st_ and x[1]["cmd"] == "goto")
        t1 = rep["stamp_ns"]
        t0 = t1 - int(rep["duration_s"] * 1e9)
        assert any(t0 < t < t1 for t in arm), st_
