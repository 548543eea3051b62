"""The task runner's command rules and motion rules, driven in-process on the fake station (no Zenoh)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from services.interfaces.platform import BaseStatus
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
    TaskReply,
)
from services.interfaces.task import TaskStateName as S
from services.task import diagram
from services.task.config import load_procedure
from services.task.machine import ACTIVE, MOTION_ALLOWED
from services.task.supervisor import devices_ready

from .conftest import ROOT
from .task_station import make

PARAMS = load_procedure(str(ROOT / "configs/procedure.toml"))
GATED = msgspec.structs.replace(PARAMS, sample=msgspec.structs.replace(PARAMS.sample, confirm=True))


def test_diagram_in_docs_is_current():
    generated = (ROOT / "docs/task-machine.md").read_text().split(diagram.MARK)[0]
    assert generated == diagram.render(), "docs/task-machine.md is stale: run python -m services.task.diagram"


class RunnerAPI(RuleBasedStateMachine):
    """Random commands, faults and time: every command counts only in the state that expects it."""

    def __init__(self) -> None:
        super().__init__()
        self.r, self.st = make(Path(tempfile.mkdtemp()), params=GATED)
        self.n = 0
        self.fault_moves: int | None = None

    @initialize(goal=st.sampled_from([S.PREFLIGHT, S.PICK_SWAB, S.GO_TO_PATIENT, S.SAMPLE, S.RETRACT, S.INTO_TUBE]),
                into_s=st.floats(0.0, 8.0))
    def mid_run(self, goal: S, into_s: float) -> None:
        """Every example starts somewhere in a run: the rules then meet every state, the mouth included."""
        assert self._send(Start, sample_id="S0", patient_id="P0").accepted
        self.run_to(goal, into_s)

    def _send(self, cmd_cls, **kw) -> TaskReply:
        self.n += 1
        rep = self.r.command(cmd_cls(id=f"c{self.n}", stamp_ns=self.st.t, seq=0, **kw))
        assert isinstance(rep, TaskReply) and rep.id == f"c{self.n}"
        self.st.drain()
        return rep

    def _in_mouth(self) -> bool:
        return self.r.ctx.may_be_in_mouth()

    @rule()
    def start(self) -> None:
        before, in_mouth, stock = self.r.state, self._in_mouth(), self.r.inventory.stock()
        # A new sample id each time: a used one is refused (Start.force), which is not what this rule checks.
        rep = self._send(Start, sample_id=f"S1-{self.n}", patient_id="P1")
        want = before in (S.IDLE, S.DONE) and not in_mouth and bool(stock.slots_full and stock.tubes_free)
        assert rep.accepted == want, (before, in_mouth, stock, rep.reason)

    @rule()
    def pause(self) -> None:
        before, paused = self.r.state, self.r.world.paused
        rep = self._send(Pause)
        assert rep.accepted == (before in ACTIVE and not paused), (before, paused, rep.reason)

    @rule()
    def resume(self) -> None:
        before, paused = self.r.state, self.r.world.paused
        rep = self._send(Resume)
        assert rep.accepted == (before in ACTIVE and paused), (before, paused, rep.reason)

    @rule()
    def confirm(self) -> None:
        waiting = self.r.ctx.gate.waiting
        rep = self._send(Confirm)
        assert rep.accepted == waiting, (self.r.state, rep.reason)
        # Never latched: whatever happened, the gate never holds a confirmation while it waits.
        assert not (self.r.ctx.gate.waiting and self.r.ctx.gate.confirmed)

    @rule()
    def status(self) -> None:
        assert self._send(Status).accepted

    @rule()
    def rearm(self) -> None:
        before, in_mouth = self.r.state, self._in_mouth()
        rep = self._send(Rearm)
        assert rep.accepted == (before == S.FAULT and not in_mouth), (before, in_mouth, rep.reason)
        if rep.accepted:
            assert self.r.state == S.IDLE

    @rule(kind=st.sampled_from([Abort, Retreat]))
    def abort_or_retreat(self, kind) -> None:
        before, in_mouth = self.r.state, self._in_mouth()
        ready = devices_ready(self.r.world) is None and self.r.stops.settled()
        rep = self._send(kind)
        withdraw = before == S.FAULT and in_mouth and ready
        if kind is Abort:
            assert rep.accepted == (before in ACTIVE or withdraw), (before, in_mouth, ready, rep.reason)
            if before in ACTIVE:
                assert self.r.state in (S.ABORTING, S.FAULT, S.IDLE)
        else:
            assert rep.accepted == withdraw, (before, in_mouth, ready, rep.reason)
        if withdraw:
            assert self.r.state in (S.WITHDRAWING, S.FAULT)

    @rule()
    def clear_swab(self) -> None:
        before, held = self.r.state, self.r.ctx.interrupted
        rep = self._send(ClearSwab, confirmation="checked: the swab is out")
        assert rep.accepted == (before == S.FAULT and held is not None), (before, held, rep.reason)
        if rep.accepted:
            assert not self._in_mouth() and self.r.state == S.FAULT

    @rule()
    def restart(self) -> None:
        """kill -9 of the runner: a new one on the same ledger and station (the devices stop where they are)."""
        import time

        from services.task.ledger import Ledger

        old_r, old_st = self.r, self.st
        in_mouth = self._in_mouth()
        old_r.ledger.interrupt_running(time.time_ns(), "restart rule")
        path = old_r.ledger.path
        old_r.ledger.close()
        self.r, self.st = make(path.parent, params=GATED, ledger=Ledger(path))
        for name in ("m_status", "homed", "b_status", "station", "pump", "held", "sealed_slot", "full_slots", "t",
                     "s_estop"):
            setattr(self.st, name, getattr(old_st, name))
        self.st.offset, self.st.alpha = old_st._offset_now(), old_st._alpha_now()
        self.st.b_status = BaseStatus.IDLE if old_st.b_status == BaseStatus.MOVING else old_st.b_status
        self.st.m_status = "idle" if old_st.m_status in ("moving", "homing") else old_st.m_status
        self.fault_moves = None
        if in_mouth:  # what the old runner knew, the new one knows: held in fault, no new run
            assert self._in_mouth(), old_r.state
            assert self.r.state == S.FAULT
            assert not self._send(Start, sample_id="S9", patient_id="P9").accepted

    @rule()
    def refill(self) -> None:
        before = self.r.state
        rep = self._send(Refill)
        assert rep.accepted == (before in (S.IDLE, S.DONE, S.FAULT)), (before, rep.reason)

    @rule(often=st.integers(0, 2))
    def estop(self, often: int) -> None:
        if often and self.r.state != S.SAMPLE:  # rarer, except in the mouth: runs must get somewhere
            return
        active = self.r.state in MOTION_ALLOWED
        self.st.estop()
        if active:
            assert self.r.state == S.FAULT
            assert self.r.cause is not None and self.r.cause.kind == "estop"

    @rule()
    def clear_devices(self) -> None:
        self.st.clear()

    @rule(name=st.sampled_from(["kinematics", "motors", "vision", "platform"]), present=st.integers(0, 2))
    def liveliness(self, name: str, present: int) -> None:
        from .task_fakes import token

        if not present and self.r.state == S.FAULT:
            return  # keep it interesting: a service lost in fault only makes the next run wait
        if present == 1 and self.r.state != S.SAMPLE:
            present = 2
        self.st.deliver("alive", token(self.st.node.keys.alive(name), bool(present)))
        self.st.drain()

    @rule(ticks=st.integers(1, 400))
    def time_passes(self, ticks: int) -> None:
        for _ in range(ticks):
            self.st.step()

    @rule(goal=st.sampled_from([S.PICK_SWAB, S.GO_TO_PATIENT, S.SAMPLE, S.RETRACT, S.BREAK_OFF, S.DONE]),
          into_s=st.floats(0.0, 8.0))
    def run_to(self, goal: S, into_s: float) -> None:
        """On to `goal` (confirming at the gate on the way, or stopping there when it is the goal), or until
        the run ends; then `into_s` into it."""
        def there() -> bool:
            s = self.r.state
            return s == goal or self.r.ctx.gate.waiting or s not in ACTIVE
        for _ in range(2):
            self.st.run(there, 120.0)
            if self.r.ctx.gate.waiting and goal not in (S.PREFLIGHT, S.PICK_SWAB, S.GO_TO_PATIENT):
                assert self._send(Confirm).accepted
        end = self.st.t + int(into_s * 1e9)
        self.st.run(lambda: self.st.t >= end or self.r.state != goal, into_s + 1)

    @invariant()
    def motion_only_where_allowed(self) -> None:
        assert all(s in MOTION_ALLOWED for s, _ in self.r.motion_log), list(self.r.motion_log)

    @invariant()
    def fault_never_moves(self) -> None:
        if self.r.state == S.FAULT:
            if self.fault_moves is None:
                self.fault_moves = len(self.r.motion_log)
            assert len(self.r.motion_log) == self.fault_moves, "motion commanded in fault"
        else:
            self.fault_moves = None

    @invariant()
    def in_mouth_only_withdrawal_moves_the_stage_away(self) -> None:
        # With the swab in the mouth the stage never goes to another station. (A restart's run held without a
        # recorded mouth is "maybe in the mouth" wherever the stage is: nothing moves then, fault_never_moves.
        # So is a restarted runner's until its first stage measurement: it holds, and the measurement settles it
        # - a run aborted at the tube rack restarts "maybe in the mouth" until the stage says tube_rack.)
        held = self.r.ctx.interrupted is not None
        if self._in_mouth() and not (held and (self.r.ctx.mouth is None or self.r.ctx.stage_measured() is None)):
            assert self.st.station == "patient"


TestRunnerAPI = RunnerAPI.TestCase
TestRunnerAPI.settings = settings(max_examples=30, stateful_step_count=20, deadline=None,
                                  suppress_health_check=[HealthCheck.too_slow])


def test_procedure_geometry_matches_the_station_design():
    """The procedure's part offsets (in each object's marker frame) are the station drawings' numbers."""
    from services.station.station import load_station

    st = load_station(ROOT / "configs/station.toml")
    markers = {m.object: m.pose for m in st.markers}

    def in_marker(obj: str, p) -> np.ndarray:
        M = markers[obj]
        return np.linalg.inv(M)[:3, :3] @ (np.asarray(p) - M[:3, 3])

    assert len(st.slots) == len(PARAMS.pick.slots_mm)
    for i, slot in enumerate(st.slots):
        np.testing.assert_allclose(in_marker("swab_holder", slot[:3, 3]), PARAMS.pick.slots_mm[i], atol=1e-6)
    assert sorted(st.tube_rims) == sorted(PARAMS.into_tube.tubes)
    for name, rim in st.tube_rims.items():
        np.testing.assert_allclose(in_marker("tube_rack", rim), PARAMS.into_tube.tubes[name], atol=1e-6)
    np.testing.assert_allclose(in_marker("patient", st.patient[:3, 3]), PARAMS.sample.entry_mm, atol=1e-6)
    # Insertion along the marker's -z is into the mouth (+x of the patient frame).
    np.testing.assert_allclose(-markers["patient"][:3, 2], st.patient[:3, 0], atol=1e-9)
    p = st.cfg.patient
    assert PARAMS.sample.nominal_depth_mm == pytest.approx(p.lips_mm + p.target_depth_mm)
    # The lift leaves the sleeve at base speed: the whole sleeve, not less.
    assert PARAMS.pick.sleeve_mm >= st.cfg.holder.sleeve_depth_mm
