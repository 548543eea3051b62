"""The world simulator service: motor states in, physics at a fixed rate, ground truth out on sim/world."""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np
import zenoh

from services.common.bus import Node, RequestFailed
from services.common.clock import make_clock
from services.common.config import resolve
from services.common.keys import Keys
from services.common.messages import CodecError, decode, peek_id
from services.common.rate import RateTimer
from services.common.runtime import ThrottledLog, stop_on_signals
from services.kinematics.robot import load_model
from services.motors.messages import MotorState

from .config import SimConfig
from .messages import BaseCmd, BaseReply, BaseRequest, BaseResult, PneumaticsReply, PneumaticsRequest
from .stage import StageError
from .station import load_station
from .world import World

log = logging.getLogger(__name__)

SERVICE = "sim"
# Physics never integrates more than this per step, even after a stall (the world just runs slow).
MAX_DT_S = 0.02


class SimService:
    """One thread: drain the inbox, step the world, answer deferred stage queries, publish."""

    def __init__(self, cfg: SimConfig, node: Node, world: World) -> None:
        self.cfg = cfg.sim
        self.node = node
        self.world = world
        self.keys = Keys(cfg.bus.prefix)
        self._pending: list[tuple[zenoh.Query, BaseRequest]] = []
        self._bad_state = ThrottledLog(log, "motor state rejected, robot shape unchanged")

    def declare(self) -> None:
        self.node.subscribe(self.keys.motors_state, "motor_state")
        self.node.queryable(self.keys.base_cmd, "base")
        self.node.queryable(self.keys.sim_tool_cmd, "tool")

    def run(self, stop: threading.Event) -> None:
        timer = RateTimer(self.cfg.rate_hz, stop)
        every = max(1, round(self.cfg.rate_hz / self.cfg.publish_hz))
        last = time.monotonic()
        k = 0
        try:
            while timer.wait():
                self._drain()
                now = time.monotonic()
                dt, last = min(now - last, MAX_DT_S), now
                for ev in self.world.step(dt):
                    log.info("world: %s", ev)
                if self._pending and not self.world.stage.moving:
                    self._finish_pending("arrived")
                if k % every == 0:
                    self.node.publish(self.keys.sim_world, self.world.snapshot(self.node.clock.now_ns(),
                                                                                self.node.seq(self.keys.sim_world)))
                k += 1
        finally:
            # Nobody may wait forever on a stage reply once the simulator is gone.
            for q, req in self._pending:
                self.node.reply_error(q, req.id, "shutdown", "simulator stopping")
                q.drop()
            self._pending.clear()

    def _drain(self) -> None:
        while True:
            try:
                item = self.node.inbox.get_nowait()
            except queue.Empty:
                return
            if item.tag == "motor_state":
                self._motor_state(item.item)
            elif item.tag == "base":
                self._base_query(item.item)
            elif item.tag == "tool":
                self.node.serve(item.item, PneumaticsRequest, self._pneumatics)

    def _motor_state(self, sample: zenoh.Sample) -> None:
        try:
            ms = decode(sample.payload.to_bytes(), MotorState)
            self.world.set_cables(ms.cable_mm(), ms.stamp_ns, ms.seq)
        except (CodecError, ValueError) as exc:
            self._bad_state(exc)

    def _pneumatics(self, req: PneumaticsRequest) -> PneumaticsReply:
        self.world.set_pneumatics(req.pump_on, req.vent_open)
        return PneumaticsReply(id=req.id, stamp_ns=self.node.clock.now_ns(), seq=self.node.seq(self.keys.sim_tool_cmd),
                               pump_on=req.pump_on, vent_open=req.vent_open)

    # --- the base stage -------------------------------------------------------------------------
    def _base_query(self, query: zenoh.Query) -> None:
        """Like Node.serve, except that a `wait` request keeps its query until the stage stops."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = decode(payload, BaseRequest)
        except CodecError as exc:
            self.node.reply_error(query, peek_id(payload), exc.code, str(exc))
            query.drop()
            return
        try:
            rep = self._base(req)
        except (StageError, RequestFailed) as exc:
            self.node.reply_error(query, req.id, exc.code, str(exc))
            query.drop()
            return
        if req.wait and self.world.stage.moving:
            self._pending.append((query, req))
            return
        self.node.reply(query, rep)
        query.drop()

    def _base(self, req: BaseRequest) -> BaseReply:
        stage = self.world.stage
        duration = 0.0
        if req.cmd is BaseCmd.GOTO:
            if req.station is None:
                raise RequestFailed("bad_request", "goto needs station")
            duration = stage.goto(req.station)
            log.info("stage: goto %s (%.2f s)", req.station, duration)
        elif req.cmd is BaseCmd.MOVE:
            if req.delta_mm is None:
                raise RequestFailed("bad_request", "move needs delta_mm (robot base axes)")
            duration = stage.move(req.delta_mm, req.speed_mm_s)
        elif req.cmd is BaseCmd.STOP:
            stage.stop()
            self._finish_pending("stopped")
        result: BaseResult = "accepted"
        if req.cmd is BaseCmd.STATUS:
            result = "status"
        elif req.cmd is BaseCmd.STOP:
            result = "stopped"
        elif req.wait and not stage.moving:
            result = "arrived"
        return self._reply(req, result, duration)

    def _reply(self, req: BaseRequest, result: BaseResult, duration: float) -> BaseReply:
        stage = self.world.stage
        return BaseReply(
            id=req.id, stamp_ns=self.node.clock.now_ns(), seq=self.node.seq(self.keys.base_cmd),
            result=result, station=stage.name,
            offset_mm=[float(v) for v in np.round(stage.offset(), 6)], moving=stage.moving, duration_s=duration,
        )

    def _finish_pending(self, result: BaseResult) -> None:
        for q, req in self._pending:
            try:
                self.node.reply(q, self._reply(req, result, 0.0))
            finally:
                q.drop()
        self._pending.clear()


def main(cfg: SimConfig, config_path: str = "configs/sim.toml") -> None:
    model = load_model(resolve(config_path, cfg.sim.robot))
    station = load_station(resolve(config_path, cfg.sim.station))
    world = World(station, model, cfg.sim.model_error, cfg.sim.stage, cfg.sim.start_station,
                  seal_failures=cfg.sim.seal_failures)
    stop = threading.Event()
    stop_on_signals(stop)
    node = Node(SERVICE, cfg.bus, make_clock(cfg.sim.clock))
    try:
        svc = SimService(cfg, node, world)
        svc.declare()
        node.announce()
        log.info("world simulator up (prefix %s, station %s)", cfg.bus.prefix, cfg.sim.start_station)
        svc.run(stop)
    finally:
        node.close()
        log.info("world simulator stopped")
