"""A deterministic in-process station for the task runner: it answers the runner's queries and publishes its
inputs on a simulated clock, so whole runs and their faults take milliseconds and no processes.

Geometry: FK puts the tool at the base origin, pointing +z; each station shows one object whose marker has
R = diag(1, -1, -1) and sits at `OBJECTS[station]` in the station's base frame at offset 0. Moving the
stage by `o` makes an object appear at `p - o`. The motors refuse a trajectory that does not start where
the arm is (a jump), as the real ones do.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.common.messages import decode
from services.interfaces import motors as mm
from services.interfaces import toolhead as vm
from services.interfaces.kinematics import FkReply, KinematicsState, PlanReply, PlanRequest, Setpoint
from services.interfaces.platform import BaseReply, BaseRequest, BaseState, BaseStatus
from services.interfaces.safety import EStop

from .task_fakes import FakeNode, SentQuery, Transport, err_reply, ok_reply, sample, token

R = np.diag([1.0, -1.0, -1.0])
OBJECTS = {"swab_holder": np.array([0.0, 0.0, -150.0]), "patient": np.array([0.0, 0.0, 50.0]),
           "tube_rack": np.array([0.0, 0.0, -120.0])}
POSE = [float(v) for v in np.eye(4).reshape(-1)]
CABLES = [60.0, 60.0, 124.0, 124.0, 184.0, 184.0, 248.0, 248.0]
SERVICES = ("kinematics", "motors", "vision", "platform", "sim")


class FakeStation:
    def __init__(self, runner: Any, node: FakeNode, tr: Transport, t0_ns: int = 10**12, dt_ns: int = 20_000_000):
        self.r, self.node, self.tr, self.p = runner, node, tr, runner.params
        self.t, self.dt = t0_ns, dt_ns
        self.answered = 0
        self.m_status, self.homed, self.alpha = "disabled", False, [0.0] * 4
        self.m_motion: tuple[str, int, int, list[float], list[float]] | None = None  # id, t0, t1, from, to
        self.b_status, self.station, self.offset = BaseStatus.DISABLED, "home", np.zeros(3)
        self.b_motion: tuple[int, int, np.ndarray, np.ndarray, SentQuery | None, BaseRequest] | None = None
        self.pump, self.sealed_slot, self.held = False, None, None
        self.full_slots, self.picked, self.tubes_filled = set(range(4)), [], []
        self.wall_mm, self.k_n_per_mm = 100.0, 0.5
        self.reply_stops = True
        self.stage_offsets: list[tuple[str, np.ndarray]] = []  # measured at every tick
        self.estops: list[str] = []
        # Every stage motion started: (runner state, station, start offset, [(delta, speed cap)]; goto: no segments).
        self.base_moves: list[tuple[str, str, np.ndarray, list[tuple[np.ndarray, float]]]] = []
        self.paths = True  # False: a stage that cannot blend (path refused `unsupported`, as the serial one)
        self.both_moving: list[tuple[str, str]] = []  # (runner state, station) at ticks with arm and stage moving
        self.s_estop = False  # the suction's e-stop latch (it keeps holding; on/vent/off refused)
        for s in SERVICES:
            self.deliver("alive", token(node.keys.alive(s)))
        self.drain()

    # --- pumping ------------------------------------------------------------------------------------
    def deliver(self, tag: str, item: Any) -> None:
        self.node._enqueue(tag, item)

    def drain(self) -> None:
        while not self.node.inbox.empty():
            it = self.node.inbox.get()
            self.r.dispatch(it.tag, it.item)

    def mono(self) -> float:
        return self.t * 1e-9

    def step(self) -> None:
        self.t += self.dt
        self._estops_from_runner()
        while self.answered < len(self.tr.sent):
            q = self.tr.sent[self.answered]
            self.answered += 1
            self._on_query(q)
        self._advance()
        if self.m_motion is not None and self.m_status == "moving" and self.b_motion is not None:
            self.both_moving.append((self.r.state.value, self.station))
        self._publish()
        self.drain()
        self.r.tick()
        self.drain()

    def run(self, until: Any, max_s: float = 120.0) -> bool:
        end = self.t + int(max_s * 1e9)
        while self.t < end:
            if until():
                return True
            self.step()
        return bool(until())

    def state(self) -> str:
        return self.r.state.value

    # --- faults to inject ---------------------------------------------------------------------------
    def estop(self, source: str = "test") -> None:
        self._latch(source)
        self.deliver("estop", sample(self.node.keys.safety_estop, EStop(stamp_ns=self.t, seq=0, source=source)))
        self.drain()

    def _latch(self, source: str) -> None:
        self.estops.append(source)
        self._end_motor("estop")
        self.m_status = "estop"
        self._end_base("estop", BaseStatus.ESTOP)
        self.s_estop = True

    def _estops_from_runner(self) -> None:
        n = sum(1 for k, _ in self.node.published if k.endswith("safety/estop"))
        while len([e for e in self.estops if e == "task"]) < n:
            self._latch("task")

    def clear(self) -> None:
        """The operator clears the latched devices (clear_fault on each)."""
        self.m_status = "idle" if self.m_status in ("estop", "fault") else self.m_status
        if self.b_status in (BaseStatus.ESTOP, BaseStatus.FAULT):
            self.b_status = BaseStatus.IDLE
        self.s_estop = False

    def kill(self, service: str) -> None:
        self.deliver("alive", token(self.node.keys.alive(service), False))
        self.drain()

    # --- queries ------------------------------------------------------------------------------------
    def _reply(self, q: SentQuery, msg: Any) -> None:
        q.on_reply(ok_reply(msg))
        q.on_end()

    def _error(self, q: SentQuery, code: str, text: str) -> None:
        q.on_reply(err_reply(q.id, code, text))
        q.on_end()

    def _hdr(self, q: SentQuery) -> dict[str, Any]:
        return {"id": q.id, "stamp_ns": self.t, "seq": 0}

    def _on_query(self, q: SentQuery) -> None:
        k = q.key
        if k.endswith("kinematics/plan"):
            req = q.msg(PlanRequest)
            a0, a1 = list(req.start_alpha_rad), list(req.target_alpha_rad)
            dur = max(0.1, max(abs(x - y) for x, y in zip(a0, a1, strict=True)) / 0.6)
            pts = [Setpoint(t_s=0.0, cable_mm=CABLES, alpha_rad=a0), Setpoint(t_s=dur, cable_mm=CABLES, alpha_rad=a1)]
            self._reply(q, PlanReply(**self._hdr(q), rate_hz=50.0, duration_s=dur, points=pts,
                                     max_cable_speed_mm_s=1.0))
        elif k.endswith("kinematics/fk"):
            self._reply(q, FkReply(**self._hdr(q), alpha_rad=[0.0] * 4, cable_mm=CABLES, tip_pose=POSE, tool_pose=POSE,
                                   backbone_mm=[[0.0, 0.0, 0.0]], section_end_index=[0, 0, 0, 0]))
        elif k.endswith("motors/cmd"):
            self._motors(q, decode(q.payload, mm.MotorCommand))  # type: ignore[arg-type]
        elif k.endswith("base/cmd"):
            self._base(q, q.msg(BaseRequest))
        elif k.endswith("tool/suction/cmd"):
            self._suction(q, q.msg(vm.SuctionCommand))
        else:
            raise AssertionError(f"unexpected query to {k}")

    def _motors(self, q: SentQuery, c: Any) -> None:
        name = type(c).__name__.lower()
        if isinstance(c, mm.Stop):
            if not self.reply_stops:
                q.on_end()
                return
            self._end_motor("stopped")
        elif self.m_status in ("estop", "fault"):
            return self._error(q, self.m_status, f"{self.m_status} latched")
        elif isinstance(c, mm.Enable):
            self.m_status = "idle" if self.m_status == "disabled" else self.m_status
        elif isinstance(c, mm.Home):
            self.m_status, self.m_motion = "homing", (c.id, self.t, self.t + 200_000_000, self.alpha, [0.0] * 4)
        elif isinstance(c, mm.Trajectory):
            if self.m_status != "idle":
                return self._error(q, "busy", f"motors {self.m_status}")
            start, end = list(c.points[0].alpha_rad), list(c.points[-1].alpha_rad)
            jump = max(abs(a - b) for a, b in zip(start, self.alpha, strict=True))
            if jump > 1e-3:
                return self._error(q, "limit", f"the trajectory starts {jump:.3f} rad from the measured angles")
            self.m_status = "moving"
            self.m_motion = (c.id, self.t, self.t + int(c.points[-1].t_s * 1e9), start, end)
        self._reply(q, mm.MotorReply(**self._hdr(q), cmd=name, status=mm.MotorStatus(self.m_status),
                                     moving=self.m_status == "moving"))

    def _end_motor(self, reason: str) -> None:
        if self.m_motion is None:
            return
        cid = self.m_motion[0]
        self.alpha = self._alpha_now()
        self.m_motion = None
        self.m_status = "estop" if reason == "estop" else "idle"
        self.deliver("motors_events", sample(self.node.keys.motors_events, mm.MotorEvent(
            stamp_ns=self.t, seq=0, kind=mm.EventKind.DONE, cmd_id=cid, reason=mm.DoneReason(reason),
            position_steps=[0] * 8)))

    def _alpha_now(self) -> list[float]:
        if self.m_motion is None:
            return self.alpha
        _, t0, t1, a0, a1 = self.m_motion
        f = min(1.0, (self.t - t0) / max(1, t1 - t0))
        return [x + f * (y - x) for x, y in zip(a0, a1, strict=True)]

    def _base(self, q: SentQuery, c: BaseRequest) -> None:
        cmd = c.cmd.value
        if cmd == "stop":
            if not self.reply_stops:
                q.on_end()
                return
            self._end_base("stopped")
            return self._reply(q, self._base_reply(q, "stopped"))
        if cmd == "status":
            return self._reply(q, self._base_reply(q, "status"))
        if cmd == "clear_fault":
            self.clear()
            return self._reply(q, self._base_reply(q, "cleared"))
        if self.b_status in (BaseStatus.ESTOP, BaseStatus.FAULT):
            return self._error(q, self.b_status.value, "latched")
        if cmd == "enable":
            self.b_status = BaseStatus.IDLE if self.b_status == BaseStatus.DISABLED else self.b_status
            return self._reply(q, self._base_reply(q, "enabled"))
        if self.b_status != BaseStatus.IDLE:
            return self._error(q, "busy" if self.b_status == BaseStatus.MOVING else "disabled", self.b_status.value)
        if cmd == "goto":
            assert c.station is not None
            start = self.offset if c.station == self.station else np.array([0.0, 0.0, 500.0])
            self.station = c.station
            dur, target = 0.2, np.zeros(3)
        elif cmd == "path":
            # Each segment at its own speed cap; the fake goes straight from the start to the end meanwhile.
            assert c.segments is not None
            if not self.paths:
                return self._error(q, "unsupported", "this stage cannot blend a path")
            start = self.offset.copy()
            target = start + sum((np.asarray(g.delta_mm) for g in c.segments), np.zeros(3))
            dur = sum(float(np.linalg.norm(g.delta_mm)) / g.speed_mm_s for g in c.segments)
        else:
            assert c.delta_mm is not None
            start, target = self.offset.copy(), self.offset + np.asarray(c.delta_mm)
            dur = float(np.linalg.norm(target - start)) / (c.speed_mm_s or 20.0)
        segs = [] if cmd == "goto" else [(np.asarray(g.delta_mm), g.speed_mm_s) for g in c.segments] \
            if c.segments is not None else [(np.asarray(c.delta_mm), c.speed_mm_s or 20.0)]
        self.base_moves.append((self.r.state.value, self.station, start.copy(), segs))
        self.b_status = BaseStatus.MOVING
        self.b_motion = (self.t, self.t + max(1, int(dur * 1e9)), start, target, q if c.wait else None, c)
        if not c.wait:
            self._reply(q, self._base_reply(q, "accepted"))

    def _base_reply(self, q: SentQuery, result: str, reason: str | None = None) -> BaseReply:
        return BaseReply(**self._hdr(q), result=result, status=self.b_status, station=self.station,  # type: ignore[arg-type]
                         offset_mm=[float(v) for v in self.offset], velocity_mm_s=[0.0] * 3,
                         moving=self.b_status == BaseStatus.MOVING, duration_s=0.0, reason=reason)  # type: ignore[arg-type]

    def _end_base(self, reason: str, status: BaseStatus = BaseStatus.IDLE) -> None:
        if self.b_motion is None:
            self.b_status = status if status != BaseStatus.IDLE else self.b_status
            return
        self.offset = self._offset_now()
        q = self.b_motion[4]
        self.b_motion = None
        self.b_status = status
        if q is not None:
            self._reply(q, self._base_reply(q, "arrived" if reason == "completed" else "stopped", reason))
        self._after_base_move()

    def _offset_now(self) -> np.ndarray:
        if self.b_motion is None:
            return self.offset
        t0, t1, a, b, _, _ = self.b_motion
        return a + min(1.0, (self.t - t0) / (t1 - t0)) * (b - a)

    def _suction(self, q: SentQuery, c: vm.SuctionCommand) -> None:
        if self.s_estop:
            return self._error(q, "estop", "suction: e-stop latched: holding, on/vent/off refused until clear_fault")
        if c.cmd == vm.SuctionCmd.ON:
            self.pump = True
            if self.station == "swab_holder":
                for i in sorted(self.full_slots):
                    if np.linalg.norm(self.offset - self._handle(i)) < 2.5:
                        self.sealed_slot = i
        elif c.cmd == vm.SuctionCmd.VENT:
            self.pump, self.sealed_slot, self.held = False, None, None
        self._reply(q, vm.SuctionReply(**self._hdr(q), cmd=c.cmd, pump_on=self.pump, vent_open=not self.pump,
                                       estop=self.s_estop))

    # --- the world ----------------------------------------------------------------------------------
    def _handle(self, i: int) -> np.ndarray:
        return np.asarray(R @ np.asarray(self.p.pick.slots_mm[i]) + OBJECTS["swab_holder"])

    def entry(self) -> np.ndarray:
        return np.asarray(R @ np.asarray(self.p.sample.entry_mm) + OBJECTS["patient"])

    def depth_mm(self) -> float:
        """How far the tool point is past the mouth's entry plane (the axis is +z), when at the patient."""
        return float(self._offset_now()[2] - self.entry()[2]) if self.station == "patient" else -1e9

    def _after_base_move(self) -> None:
        if self.sealed_slot is not None and np.linalg.norm(self.offset - self._handle(self.sealed_slot)) > 20:
            self.held, self.sealed_slot = self.sealed_slot, None
            self.full_slots.discard(self.held)
            self.picked.append(self.held)
        if self.station == "tube_rack" and self.held is not None:
            for name, rim in self.p.into_tube.tubes.items():
                r = R @ np.asarray(rim) + OBJECTS["tube_rack"]
                inside = np.linalg.norm((self.offset - r)[:2]) < 2 and self.offset[2] - r[2] > 50
                if inside and name not in self.tubes_filled:
                    self.tubes_filled.append(name)

    def _advance(self) -> None:
        if self.m_motion is not None and self.t >= self.m_motion[2]:
            if self.m_status == "homing":
                self.homed, self.m_motion, self.m_status, self.alpha = True, None, "idle", [0.0] * 4
            else:
                self._end_motor("completed")
        if self.b_motion is not None and self.t >= self.b_motion[1]:
            self._end_base("completed")

    def _force(self) -> float:
        if self.station == "patient":
            return self.k_n_per_mm * max(0.0, self.depth_mm() - self.wall_mm)
        if self.station == "tube_rack" and self.held is not None:
            bend = math.degrees(self._alpha_now()[3]) - self.p.into_tube.survey_alpha_deg[3]
            return 0.3 if 0.1 < bend < 9.0 else 0.0
        return 0.0

    def _publish(self) -> None:
        k, t = self.node.keys, self.t
        moving = self.m_status in ("moving", "homing")
        readings = [mm.MotorReading(name=f"m{i}", cable=f"c{i + 1}", position_steps=0, cable_mm=c,
                                    velocity_mm_s=1.0 if moving else 0.0, target_mm=c, following_error_mm=0.0)
                    for i, c in enumerate(CABLES)]
        self.deliver("motors_state", sample(k.motors_state, mm.MotorState(
            stamp_ns=t, seq=0, status=mm.MotorStatus(self.m_status), homed=self.homed,
            enabled=self.m_status != "disabled", motors=readings)))
        self.deliver("kin_state", sample(k.kinematics_state, KinematicsState(
            stamp_ns=t, seq=0, source_seq=0, alpha_rad=self._alpha_now(), cable_mm=CABLES, tip_pose=POSE,
            tool_pose=POSE, backbone_mm=[[0.0, 0.0, 0.0]], section_end_index=[0, 0, 0, 0], cable_residual_mm=0.0)))
        off = self._offset_now()
        self.stage_offsets.append((self.station, off.copy()))
        self.deliver("base_state", sample(k.base_state, BaseState(
            stamp_ns=t, seq=0, status=self.b_status, station=self.station, offset_mm=[float(v) for v in off],
            velocity_mm_s=[0.0] * 3, moving=self.b_motion is not None)))
        sealed = self.pump and (self.sealed_slot is not None or self.held is not None)
        self.deliver("suction", sample(k.tool_suction_state, vm.SuctionState(
            stamp_ns=t, seq=0, pressure_kpa=-40.0 if sealed else 0.0, sealed=sealed, pump_on=self.pump,
            vent_open=not self.pump, estop=self.s_estop)))
        self.deliver("force", sample(k.tool_force, vm.ForceReading(stamp_ns=t, seq=0, force_n=self._force())))
        obj = OBJECTS.get(self.station)
        if obj is not None and self.b_motion is None and (t // self.dt) % 3 == 0:
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = R, obj - off
            det = vm.Detection(object_id=self.station, marker_id=0, pose_base=[float(v) for v in M.reshape(-1)],
                               pose_camera=POSE, reprojection_error_px=0.5, range_mm=100.0)
            self.deliver("detections", sample(k.tool_detections, vm.Detections(
                stamp_ns=t, seq=0, frame_stamp_ns=t, frame_seq=0, tip_stamp_ns=t, camera="tip", detections=[det])))


def make(tmp_path: Any, params: Any = None, cfg: Any = None, steps: Any = None, ledger: Any = None
         ) -> tuple[Any, FakeStation]:
    """A runner on a fake node and transport, and the station that drives it (sim stamp window)."""
    from services.task.config import TaskParams, load_procedure
    from services.task.ledger import Ledger
    from services.task.runner import Runner
    from services.task.steps import make_step

    from .conftest import ROOT

    node, tr = FakeNode(), Transport()
    holder: list[FakeStation] = []
    r = Runner(node, ledger or Ledger(tmp_path / "ledger.sqlite"),  # type: ignore[arg-type]
               params or load_procedure(str(ROOT / "configs/procedure.toml")), steps or make_step,
               cfg=cfg or TaskParams(clock="sim"), transport=tr, connected=lambda: node.connected,
               monotonic=lambda: holder[0].mono() if holder else 0.0)
    st = FakeStation(r, node, tr)
    holder.append(st)
    return r, st


def cmd(r: Any, st: FakeStation, cls: type, **kw: Any) -> Any:
    """Send a task command the way task/cmd does; returns the reply."""
    st.n_cmd = getattr(st, "n_cmd", 0) + 1
    rep = r.command(cls(id=f"t{st.n_cmd}", stamp_ns=st.t, seq=0, **kw))
    st.drain()
    return rep


def start(r: Any, st: FakeStation, sample_id: str = "S1") -> Any:
    from services.interfaces.task import Start

    rep = cmd(r, st, Start, sample_id=sample_id, patient_id="P1")
    assert rep.accepted, rep.reason
    return rep


def events(st: FakeStation, kind: str | None = None) -> list[Any]:
    return [m for k, m in st.node.published if k.endswith("task/events") and (kind is None or m.kind == kind)]


def transitions(st: FakeStation) -> list[str]:
    return [e.dest.value for e in events(st, "transition")]


def notes(st: FakeStation) -> list[str]:
    return [e.reason for e in events(st, "note")]


def queries(st: FakeStation, suffix: str) -> list[SentQuery]:
    return [q for q in st.tr.sent if q.key.endswith(suffix)]
