"""The task runner's command API and safety rules, driven in-process with fakes (no Zenoh, no processes)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from services.common.messages import decode
from services.interfaces.platform import BaseReply, BaseRequest
from services.kinematics.messages import FkReply, FkRequest, KinematicsState, PlanReply, PlanRequest, Setpoint
from services.motors import messages as mm
from services.task import diagram
from services.task.config import load_procedure
from services.task.ledger import Ledger
from services.task.machine import MOTION_ALLOWED
from services.task.messages import Abort, Confirm, Pause, Rearm, Resume, Start, Status, TaskReply
from services.task.messages import TaskStateName as S
from services.task.runner import Runner
from services.task.steps import make_step
from services.vision import messages as vm

from .conftest import ROOT
from .task_fakes import FakeNode, Transport, err_reply, ok_reply, sample, token

PARAMS = load_procedure(str(ROOT / "configs/procedure.toml"))
POSE = [float(v) for v in np.eye(4).reshape(-1)]
CABLES = [60.0, 60.0, 124.0, 124.0, 184.0, 184.0, 248.0, 248.0]


def test_diagram_in_docs_is_current():
    assert (ROOT / "docs/task-machine.md").read_text() == diagram.render(), \
        "docs/task-machine.md is stale: run python -m services.task.diagram"


def make_runner(tmp_path) -> tuple[Runner, FakeNode, Transport]:
    node = FakeNode()
    tr = Transport()
    r = Runner(node, Ledger(tmp_path / "ledger.sqlite"), PARAMS, make_step)  # type: ignore[arg-type]
    r.query = tr  # type: ignore[method-assign]
    return r, node, tr


def reply_for(q, accepted: bool = True):
    """A plausible reply to any query the runner sends, echoing its id."""
    rid, hdr = q.id, {"stamp_ns": 1, "seq": 0}
    if not accepted:
        return err_reply(rid, "rejected", "fake rejection")
    if q.key.endswith("kinematics/plan"):
        q.msg(PlanRequest)
        pts = [Setpoint(t_s=0.0, cable_mm=CABLES, alpha_rad=[0, 0, 0, 0]),
               Setpoint(t_s=0.1, cable_mm=CABLES, alpha_rad=[0, 0, 0, 0])]
        return ok_reply(PlanReply(id=rid, **hdr, rate_hz=10.0, duration_s=0.1, points=pts, max_cable_speed_mm_s=0.0))
    if q.key.endswith("kinematics/fk"):
        q.msg(FkRequest)
        return ok_reply(FkReply(id=rid, **hdr, alpha_rad=[0, 0, 0, 0], cable_mm=CABLES, tip_pose=POSE, tool_pose=POSE,
                                backbone_mm=[[0, 0, 0]], section_end_index=[0, 0, 0, 0]))
    if q.key.endswith("motors/cmd"):
        cmd = decode(q.payload, mm.MotorCommand)  # type: ignore[arg-type]
        return ok_reply(mm.MotorReply(id=rid, **hdr, cmd=type(cmd).__name__.lower(), status=mm.MotorStatus.IDLE))
    if q.key.endswith("base/cmd"):
        q.msg(BaseRequest)
        return ok_reply(BaseReply(id=rid, **hdr, result="arrived", station="home", offset_mm=[0, 0, 0], moving=False,
                                  duration_s=0.0))
    if q.key.endswith("tool/suction/cmd"):
        c = q.msg(vm.SuctionCommand)
        return ok_reply(vm.SuctionReply(id=rid, **hdr, cmd=c.cmd, pump_on=c.cmd == "on", vent_open=c.cmd == "vent"))
    raise AssertionError(f"unexpected query to {q.key}")


def motor_state(stamp: int, status=mm.MotorStatus.IDLE, homed=True) -> mm.MotorState:
    readings = [mm.MotorReading(name=f"m{i}", cable=f"c{i + 1}", position_steps=0, cable_mm=c, velocity_mm_s=0.0,
                                target_mm=c, following_error_mm=0.0) for i, c in enumerate(CABLES)]
    return mm.MotorState(stamp_ns=stamp, seq=0, status=status, homed=homed, enabled=True, motors=readings)


class RunnerAPI(RuleBasedStateMachine):
    """Random commands, inputs and replies: motion only where allowed; abort and e-stop always accepted."""

    def __init__(self) -> None:
        super().__init__()
        import tempfile
        from pathlib import Path

        self.tmp = Path(tempfile.mkdtemp())
        self.r, self.node, self.tr = make_runner(self.tmp)
        self.answered = 0
        self.t = 1_000_000_000
        self.n = 0
        for svc in ("kinematics", "motors", "vision", "sim"):
            self.r.handle("alive", token(self.node.keys.alive(svc)))

    def _id(self) -> str:
        self.n += 1
        return f"c{self.n}"

    def _drain(self) -> None:
        while not self.node.inbox.empty():
            tag, item = self.node.inbox.get()
            self.r.handle(tag, item)

    def _tick(self, dt_ns: int = 50_000_000) -> None:
        self.t += dt_ns
        self.r.handle("motors_state", sample(self.node.keys.motors_state, motor_state(self.t)))

    @rule(kind=st.sampled_from(["start", "pause", "resume", "confirm", "status", "rearm"]))
    def command(self, kind: str) -> None:
        before = self.r.state
        hdr = {"id": self._id(), "stamp_ns": self.t, "seq": 0}
        cmd = {"start": lambda: Start(**hdr, sample_id="S1", patient_id="P1"), "pause": lambda: Pause(**hdr),
               "resume": lambda: Resume(**hdr), "confirm": lambda: Confirm(**hdr), "status": lambda: Status(**hdr),
               "rearm": lambda: Rearm(**hdr)}[kind]()
        rep = self.r.command(cmd)
        assert isinstance(rep, TaskReply) and rep.id == hdr["id"]
        if kind == "start":
            assert rep.accepted == (before in (S.IDLE, S.DONE)), (before, rep.reason)
        if kind == "status":
            assert rep.accepted
        self._drain()

    @rule()
    def abort(self) -> None:
        rep = self.r.command(Abort(id=self._id(), stamp_ns=self.t, seq=0))
        assert rep.accepted, rep.reason
        assert self.r.state not in (S.PREFLIGHT, S.PICK_SWAB, S.GO_TO_PATIENT, S.SAMPLE, S.INTO_TUBE, S.BREAK_OFF)
        self._drain()

    @rule()
    def estop(self) -> None:
        active = self.r.state in MOTION_ALLOWED
        self.r.handle("estop", sample(self.node.keys.safety_estop, b'{"source":"test"}'))
        if active:
            assert self.r.state == S.FAULT
        self._drain()

    @precondition(lambda self: len(self.tr.sent) > self.answered)
    @rule(accept=st.booleans())
    def answer(self, accept: bool) -> None:
        q = self.tr.sent[self.answered]
        self.answered += 1
        if q.on_end is None:  # fire-and-forget stops
            return
        q.on_reply(reply_for(q, accept))
        q.on_end()
        self._drain()

    @rule(dt=st.integers(1, 4_000_000_000))
    def time_passes(self, dt: int) -> None:
        self._tick(dt)
        ks = KinematicsState(stamp_ns=self.t, seq=0, source_seq=0, alpha_rad=[0, 0, 0, 0], cable_mm=CABLES,
                             tip_pose=POSE, tool_pose=POSE, backbone_mm=[[0, 0, 0]], section_end_index=[0, 0, 0, 0],
                             cable_residual_mm=0.0)
        self.r.handle("kin_state", sample(self.node.keys.kinematics_state, ks))
        su = vm.SuctionState(stamp_ns=self.t, seq=0, pressure_kpa=-40.0, sealed=True, pump_on=True, vent_open=False)
        self.r.handle("suction", sample(self.node.keys.tool_suction_state, su))
        self._drain()

    @rule(name=st.sampled_from(["kinematics", "motors", "vision"]), present=st.booleans())
    def liveliness(self, name: str, present: bool) -> None:
        was_active = self.r.state in MOTION_ALLOWED and self.r.state not in (S.ABORTING, S.PREFLIGHT)
        self.r.handle("alive", token(self.node.keys.alive(name), present))
        if not present and was_active:
            assert self.r.state == S.FAULT
        self._drain()

    @invariant()
    def motion_only_where_allowed(self) -> None:
        assert all(s in MOTION_ALLOWED for s, _ in self.r.motion_log), self.r.motion_log

    @invariant()
    def fault_never_moves(self) -> None:
        if self.r.state == S.FAULT:
            self._mark = len(self.r.motion_log) if not hasattr(self, "_mark") else self._mark
            assert len(self.r.motion_log) == self._mark, "motion commanded in fault"
        elif hasattr(self, "_mark"):
            del self._mark


TestRunnerAPI = RunnerAPI.TestCase
TestRunnerAPI.settings = settings(max_examples=60, stateful_step_count=40, deadline=None,
                                  suppress_health_check=[HealthCheck.too_slow])


def test_procedure_geometry_matches_the_station_design():
    """The procedure's part offsets (in each object's marker frame) are the station drawings' numbers."""
    from services.sim.station import load_station

    st = load_station(ROOT / "configs/station.toml")
    markers = {m.object: m.pose for m in st.markers}

    def in_marker(obj: str, p) -> np.ndarray:
        M = markers[obj]
        return np.linalg.inv(M)[:3, :3] @ (np.asarray(p) - M[:3, 3])

    for i, slot in enumerate(st.slots):
        np.testing.assert_allclose(in_marker("swab_holder", slot[:3, 3]), PARAMS.pick.slots_mm[i], atol=1e-6)
    for name, rim in st.tube_rims.items():
        np.testing.assert_allclose(in_marker("tube_rack", rim), PARAMS.into_tube.tubes[name], atol=1e-6)
    np.testing.assert_allclose(in_marker("patient", st.patient[:3, 3]), PARAMS.sample.entry_mm, atol=1e-6)
    # Insertion along the marker's -z is into the mouth (+x of the patient frame).
    np.testing.assert_allclose(-markers["patient"][:3, 2], st.patient[:3, 0], atol=1e-9)
    p = st.cfg.patient
    assert PARAMS.sample.nominal_depth_mm == pytest.approx(p.lips_mm + p.target_depth_mm)
