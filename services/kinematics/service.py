"""The kinematics service: FK, IK and motion plans over Zenoh, and the robot state from motor states."""

from __future__ import annotations

import logging
import math
import queue
import threading

import msgspec
import numpy as np
import zenoh

from services.common import memory
from services.common.bus import BusConfig, Node, RequestFailed, matching
from services.common.clock import make_clock
from services.common.config import resolve
from services.common.messages import CodecError, decode
from services.common.runtime import ThrottledLog, stop_on_signals
from services.interfaces.kinematics import (
    FkReply,
    FkRequest,
    IkReply,
    IkRequest,
    KinematicsState,
    PlanReply,
    PlanRequest,
)
from services.interfaces.motors import MotorState
from services.robot_model import ik as ik_mod
from services.robot_model import model as m
from services.robot_model import plan as plan_mod
from services.robot_model import seed
from services.robot_model.robot import RobotModel, load_model

from . import plans
from .config import KinematicsConfig

log = logging.getLogger(__name__)

SERVICE = "kinematics"


def _flat(T: np.ndarray) -> list[float]:
    return [float(v) for v in T.reshape(-1)]


class KinematicsService:
    """Answers FK/IK/plan queries and turns every motor state into a kinematics state, on one thread."""

    def __init__(self, cfg: KinematicsConfig, node: Node, model: RobotModel,
                 cable_limits: plan_mod.CableLimits | None = None) -> None:
        self.cfg = cfg.kinematics
        self.cable_limits = cable_limits  # every plan keeps the cables within them (the motors' config)
        self.node = node
        self.model = model
        self.keys = node.keys
        self._alpha_est = np.zeros(4)  # the latest estimate: default start of IK and plans
        self._bad_state = ThrottledLog(log, "motor state rejected")
        # The last motor state's cable lengths and what was computed from them: a motor set at rest
        # repeats its lengths exactly (integer steps), so its states reuse the FK instead of redoing it.
        self._cables: tuple[float, ...] | None = None
        self._computed: tuple[tuple[float, ...], KinematicsState] | None = None
        self._state_pub: zenoh.Publisher | None = None
        self.fk_runs = 0  # robot states computed (the others reused one, or had nobody subscribed)

    def declare(self) -> None:
        k = self.keys
        self.node.queryable(k.kinematics_fk, "fk")
        self.node.queryable(k.kinematics_ik, "ik")
        self.node.queryable(k.kinematics_plan, "plan")
        self.node.subscribe(k.motors_state, "motor_state")
        self._state_pub = self.node.publisher(k.kinematics_state)

    @property
    def _alpha(self) -> np.ndarray:
        """The latest estimated angles, computed from the last motor state when it was not yet."""
        if self._cables is not None and (self._computed is None or self._computed[0] != self._cables):
            try:
                self._alpha_est = m.cable_fk(self.model, list(self._cables), tol_mm=self.cfg.cable_tol_mm).alpha
            except ValueError as exc:
                self._bad_state(exc)
            self._cables = None  # judged once: a bad state keeps the previous estimate, as before
        return self._alpha_est

    def run(self, stop: threading.Event) -> None:
        served = False  # a query was answered since the last trim
        while not stop.is_set():
            try:
                item = self.node.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if item.tag == "motor_state":
                self.on_motor_state(item.item)
            elif item.tag == "fk":
                self.node.serve(item.item, FkRequest, self.fk)
                served = True
            elif item.tag == "ik":
                self.node.serve(item.item, IkRequest, self.ik)
                served = True
            elif item.tag == "plan":
                self.node.serve(item.item, PlanRequest, self.plan)
                served = True
            if served and self.node.inbox.empty():
                # IK, plans and backbones leave MB-sized numpy temporaries in the heap (kinematics grew
                # 8-14 MB over a run): handed back once the replies are out and nothing waits.
                memory.trim()
                served = False

    # --- queries --------------------------------------------------------------------------------
    def _stamp(self) -> tuple[int, int]:
        return self.node.clock.now_ns(), 0

    def fk(self, req: FkRequest) -> FkReply:
        if (req.alpha_rad is None) == (req.cable_mm is None):
            raise RequestFailed("bad_request", "give exactly one of alpha_rad or cable_mm")
        residual = 0.0
        try:
            if req.cable_mm is not None:
                res = m.cable_fk(self.model, req.cable_mm, tol_mm=self.cfg.cable_tol_mm)
                alpha = res.alpha
                residual = float(np.max(np.abs(res.residual_mm)))
                cables = np.asarray(req.cable_mm, dtype=float)
            else:
                assert req.alpha_rad is not None
                alpha = m.check_alpha(self.model, req.alpha_rad)
                cables = m.cable_lengths(self.model, alpha)
        except m.CableLengthError as exc:
            raise RequestFailed("inconsistent_cables", str(exc)) from exc
        except ValueError as exc:
            raise RequestFailed("out_of_range", str(exc)) from exc
        pts, idx = m.backbone(self.model, alpha, req.samples_per_section)
        return FkReply(
            id=req.id, stamp_ns=self.node.clock.now_ns(), seq=self.node.seq(self.keys.kinematics_fk),
            alpha_rad=[float(a) for a in alpha], cable_mm=[float(c) for c in cables],
            tip_pose=_flat(m.fk(self.model, alpha)),
            tool_pose=_flat(m.tool_pose(self.model, alpha, req.swab_held)),
            backbone_mm=pts.tolist(), section_end_index=[int(i) for i in idx[1:]],
            cable_residual_mm=residual,
        )

    def ik(self, req: IkRequest) -> IkReply:
        alpha0 = self._alpha if req.alpha0_rad is None else np.asarray(req.alpha0_rad)
        try:
            alpha0 = m.check_alpha(self.model, alpha0, "alpha0_rad")
            res = ik_mod.solve_ik(
                self.model, req.target_mm, alpha0=alpha0, direction=req.direction,
                swab_held=req.swab_held, pos_tol_mm=self.cfg.ik_pos_tol_mm,
                dir_tol_rad=math.radians(self.cfg.ik_dir_tol_deg),
            )
        except ValueError as exc:
            raise RequestFailed("bad_request", str(exc)) from exc
        if not res.reachable:
            near = ", ".join(f"{v:.3f}" for v in res.tool_point)
            raise RequestFailed(
                "unreachable",
                f"target {list(req.target_mm)} mm is unreachable ({res.reason}); nearest reachable tool point "
                f"[{near}] mm, position residual {res.position_residual_mm:.3f} mm, direction residual "
                f"{math.degrees(res.direction_residual_rad):.2f} deg",
            )
        return IkReply(
            id=req.id, stamp_ns=self.node.clock.now_ns(), seq=self.node.seq(self.keys.kinematics_ik),
            alpha_rad=[float(a) for a in res.alpha], cable_mm=[float(c) for c in res.cable_lengths],
            tool_point_mm=[float(v) for v in res.tool_point],
            position_residual_mm=float(res.position_residual_mm),
            direction_residual_rad=float(res.direction_residual_rad),
        )

    def plan(self, req: PlanRequest) -> PlanReply:
        start = self._alpha if req.start_alpha_rad is None else np.asarray(req.start_alpha_rad)
        p = plans.make_plan(self.model, req, start, self.cable_limits)
        return plans.reply(p, req, self.node.clock.now_ns(), self.node.seq(self.keys.kinematics_plan))

    # --- state ----------------------------------------------------------------------------------
    def on_motor_state(self, sample: zenoh.Sample) -> None:
        try:
            ms = decode(sample.payload.to_bytes(), MotorState)
        except CodecError as exc:
            # A bad state is not published as a robot pose; it is counted and logged (rate limited).
            self._bad_state(exc)
            return
        cables = tuple(ms.cable_mm())
        pub = self._state_pub
        if pub is not None and not matching(pub):
            # Nobody subscribes to the robot state: keep the lengths, compute the angles only when a query
            # needs them as its default start (`_alpha`).
            self._cables = cables
            return
        fresh = self._computed is None or self._computed[0] != cables
        if fresh:
            try:
                res = m.cable_fk(self.model, list(cables), tol_mm=self.cfg.cable_tol_mm)
            except ValueError as exc:
                self._bad_state(exc)
                return
            pts, idx = m.backbone(self.model, res.alpha, self.cfg.backbone_samples)
            self._computed = (cables, KinematicsState(
                stamp_ns=ms.stamp_ns, seq=0, source_seq=ms.seq,
                alpha_rad=[float(a) for a in res.alpha], cable_mm=list(cables),
                tip_pose=_flat(m.fk(self.model, res.alpha)),
                tool_pose=_flat(m.tool_pose(self.model, res.alpha, False)),
                backbone_mm=pts.tolist(), section_end_index=[int(i) for i in idx[1:]],
                cable_residual_mm=float(np.max(np.abs(res.residual_mm))),
            ))
            self._alpha_est, self._cables = res.alpha, None
            self.fk_runs += 1
        # The same robot state as the last one computed, stamped as this motor state.
        assert self._computed is not None
        state = msgspec.structs.replace(self._computed[1], stamp_ns=ms.stamp_ns,
                                        seq=self.node.seq(self.keys.kinematics_state), source_seq=ms.seq)
        if fresh:
            self.node.publish(self.keys.kinematics_state, state)  # checked against its type once
        else:
            # A repeat differs from the checked one only in stamp_ns and source_seq (of a motor state that
            # decoded, so within the same bounds) and our own seq: its round-trip check would be the same.
            self.node.publish_raw(self.keys.kinematics_state, msgspec.json.encode(state))


def main(cfg: KinematicsConfig, config_path: str = "configs/kinematics.toml") -> None:
    model = load_model(resolve(config_path, cfg.kinematics.robot))
    cable_limits = plans.load_cable_limits(resolve(config_path, cfg.kinematics.motors), model)
    # The IK seed tables before the service is announced, so no request pays for building them (0.1-1.4 s).
    log.info("IK seed tables built in %.2f s", seed.warm(model))
    stop = threading.Event()
    stop_on_signals(stop)
    node = Node(SERVICE, cfg.bus, make_clock(cfg.kinematics.clock))
    try:
        svc = KinematicsService(cfg, node, model, cable_limits)
        svc.declare()
        node.announce()
        log.info("kinematics service up (prefix %s)", cfg.bus.prefix)
        svc.run(stop)
    finally:
        node.close()
        log.info("kinematics service stopped")


__all__ = ["BusConfig", "KinematicsService", "main"]
