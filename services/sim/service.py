"""The world simulator service: motor states in, physics at a fixed rate, ground truth out on sim/world.

It also plays the base stage's motion controller on `<prefix>/sim/stage/cmd` (services/interfaces/sim_stage.py),
the link that the platform service's `sim` backend drives every control cycle.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec
import zenoh

from services.common.bus import Inbound, Node
from services.common.clock import make_clock
from services.common.config import resolve
from services.common.encoding import exact_only
from services.common.keys import Keys
from services.common.messages import CodecError, decode, peek_id
from services.common.runtime import ThrottledLog, stop_on_signals
from services.interfaces.motors import MotorState
from services.interfaces.sim import PneumaticsReply, PneumaticsRequest
from services.interfaces.sim_stage import SimStageCmd, SimStageRequest
from services.robot_model.robot import load_model
from services.station.station import load_station

from .config import SimConfig
from .link import StageLink
from .pacing import PhysicsPacer
from .snapshot import RestThinning
from .stage import StageError
from .world import World

log = logging.getLogger(__name__)

SERVICE = "sim"
# Physics never integrates more than this per step, even after a stall (the world just runs slow).
MAX_DT_S = 0.02
# The simulator's own Zenoh session without shared memory: sim/world (3-5 kB, just over Zenoh's 3 kB threshold)
# went through a 16 MB pool that a run touched whole (+16 MB resident here and in its readers, +9 MB of
# allocator state), for no gain at this size and rate; the payloads and the delivery are the same.
SESSION_SETTINGS = {"transport/shared_memory/enabled": "false"}
# Link queries Zenoh holds for the link thread: the platform has one in flight at a time (it waits for each reply).
LINK_QUEUE = 64


class SimService:
    """The physics thread (inbox, world step, link deadman, publish) and the stage-link thread.

    The link has its own thread so that the platform's once-per-cycle exchange is answered at once instead
    of waiting up to a physics period in the inbox; both threads touch the world under one lock.

    A still world (a fixed point of the physics, unchanged since the last snapshot given to the thinning) is
    not stepped 100 times a second: the physics thread sleeps until the next step that sends something
    (PhysicsPacer.rest); every input wakes it (motor state, pneumatics, a stage command), and one that changes
    anything has its step at the next grid deadline, as when every step runs.
    """

    def __init__(self, cfg: SimConfig, node: Node, world: World) -> None:
        self.cfg = cfg.sim
        self.node = node
        self.world = world
        self.keys = Keys(cfg.bus.prefix)
        self.lock = threading.Lock()
        self.link = StageLink(world.stage, cfg.sim.stage.link_timeout_s, node.clock.now_ns(),
                              cycle_s=1.0 / cfg.sim.rate_hz)
        self._link_qbl: Any = None
        self._bad_state = ThrottledLog(log, "motor state rejected, robot shape unchanged")
        self.published = 0  # sim/world samples sent
        self.thinning = RestThinning(cfg.sim.rate_hz, cfg.sim.publish_hz, cfg.sim.rest_publish_hz, cfg.sim.rest_after_s)
        self.wake = threading.Event()  # an input arrived (the physics thread may be at rest)
        self._tool_qbl: Any = None
        self._link_rev = 0  # stage commands handled (under the lock): the stage may have changed
        self._seen = (-1, -1)  # (world.changes, _link_rev) of the last snapshot given to the thinning
        self.pacer: PhysicsPacer | None = None

    def declare(self) -> None:
        self.node.on_sample(self.keys.motors_state, self._arrived("motor_state"))
        self._tool_qbl = self.node.session.declare_queryable(
            self.keys.sim_tool_cmd, exact_only(self.keys.sim_tool_cmd, self._arrived("tool")))
        # Not through the inbox, nor through a Python callback: Zenoh queues the link's queries in its own channel
        # and the link thread takes them from it (one thread hop, not two, 50 times a second while moving).
        self._link_qbl = self.node.session.declare_queryable(self.keys.sim_stage_cmd,
                                                              zenoh.handlers.FifoChannel(LINK_QUEUE))

    def _arrived(self, tag: str) -> Callable[[Any], None]:
        """A callback that only enqueues into the node's inbox (as Node.subscribe's) and wakes the physics thread."""
        inbox, wake, node = self.node.inbox, self.wake, self.node

        def put(item: Any) -> None:
            try:
                inbox.put_nowait(Inbound(tag, item))
            except queue.Full:
                node.dropped += 1  # never block a Zenoh thread (as Node's own callbacks)
            wake.set()
        return put

    def close_link(self) -> None:
        """Undeclare the link's queryable: its channel closes, and the link thread ends once it is empty."""
        self._undeclare("_link_qbl")

    def undeclare(self) -> None:
        for name in ("_link_qbl", "_tool_qbl"):
            self._undeclare(name)

    def _undeclare(self, name: str) -> None:
        qbl = getattr(self, name)
        if qbl is not None:
            try:
                qbl.undeclare()
            except Exception as exc:
                log.debug("undeclare failed: %s", exc)
            setattr(self, name, None)

    def run(self, stop: threading.Event) -> None:
        pacer = self.pacer = PhysicsPacer(self.cfg.rate_hz, stop, self.wake)
        every = self.thinning.every
        last = time.monotonic()
        k = 0
        while pacer.wait():
            self._drain()
            now = time.monotonic()
            dt, last = min(now - last, MAX_DT_S), now
            with self.lock:
                stopped = self.link.check()
                events = self.world.step(dt)
                if stopped is not None:
                    events.append(stopped)
                    self.world.events = [*self.world.events, stopped][-32:]
                    self.world.changes += 1
                snap = None
                if k % every == 0:
                    snap = self.world.snapshot(self.node.clock.now_ns(), 0)
                    seen = (self.world.changes, self._link_rev)
            for ev in events:
                log.info("world: %s", ev)
            if snap is not None:
                self._seen = seen
                due = self.thinning.due(k, snap)
                if due is not None:
                    snap.seq = self.node.seq(self.keys.sim_world)
                    if due:
                        # It differs from the checked one only in stamps and seqs: the same round-trip check.
                        self.node.publish_raw(self.keys.sim_world, msgspec.json.encode(snap))
                    else:
                        self.node.publish(self.keys.sim_world, snap)
                    self.published += 1
            k += 1
            passed = pacer.rest(self.thinning.idle_steps(k), self._still)
            if passed:
                k += passed
                last = max(last, pacer.deadline())  # the steps passed over count as done: dt stays one period

    def _still(self) -> bool:
        """Whether the steps ahead would change nothing and send nothing: inputs taken in first, then the world at
        a fixed point, unchanged (no step run, no input applied, no stage command) since the last snapshot the
        thinning saw, which is then what each of them would give again (but for stamps)."""
        self._drain()
        with self.lock:
            return (self.world.changes, self._link_rev) == self._seen and self.world.at_fixed_point()

    def run_link(self, stop: threading.Event) -> None:
        """Serve the link's queries until its queryable is undeclared (close_link); once `stop` is set, each
        one still queued gets a shutdown error (nobody waits on a link request once the simulator is gone)."""
        channel = self._link_qbl.handler
        key = self.keys.sim_stage_cmd
        while True:
            try:
                q = channel.recv()  # blocks without the GIL until a query arrives or the channel closes
            except zenoh.ZError:
                return  # closed and empty: the queryable was undeclared
            try:
                if str(q.key_expr) != key:
                    continue  # a wildcard query carries no request (encoding.exact_only): dropped unanswered
                # A real controller hears its host when the bytes arrive, not when its firmware gets to them:
                # the link timeout measures the host's silence, not this process's scheduling (docs/timing.md).
                # This thread waits in recv, so it takes a query up when it arrives, as the callback did.
                self.link.heard(time.monotonic())
                if stop.is_set():
                    self.node.reply_error(q, None, "shutdown", "simulator stopping")
                    continue
                self._link_query(q)
            except Exception:  # a bug must cost one request, never the link
                log.exception("stage link request failed")
            finally:
                q.drop()

    def _link_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = decode(payload, SimStageRequest)
        except CodecError as exc:
            self.node.reply_error(query, peek_id(payload), exc.code, str(exc))
            return
        seq = self.node.seq(self.keys.sim_stage_cmd)
        try:
            with self.lock:
                rep = self.link.handle(req, self.node.clock.now_ns(), seq)
                if req.cmd is not SimStageCmd.STATUS:
                    self._link_rev += 1
        except StageError as exc:
            self.node.reply_error(query, req.id, exc.code, str(exc))
            return
        finally:
            if req.cmd is not SimStageCmd.STATUS:
                self.wake.set()  # the stage may move: the physics thread runs every step again
        self.node.reply(query, rep)

    def _drain(self) -> None:
        while True:
            try:
                item = self.node.inbox.get_nowait()
            except queue.Empty:
                return
            if item.tag == "motor_state":
                self._motor_state(item.item)
            elif item.tag == "tool":
                self.node.serve(item.item, PneumaticsRequest, self._pneumatics)

    def _motor_state(self, sample: zenoh.Sample) -> None:
        try:
            ms = decode(sample.payload.to_bytes(), MotorState)
            with self.lock:
                self.world.set_cables(ms.cable_mm(), ms.stamp_ns, ms.seq)
        except (CodecError, ValueError) as exc:
            self._bad_state(exc)

    def _pneumatics(self, req: PneumaticsRequest) -> PneumaticsReply:
        with self.lock:
            self.world.set_pneumatics(req.pump_on, req.vent_open)
        return PneumaticsReply(id=req.id, stamp_ns=self.node.clock.now_ns(), seq=self.node.seq(self.keys.sim_tool_cmd),
                               pump_on=req.pump_on, vent_open=req.vent_open)


def main(cfg: SimConfig, config_path: str = "configs/sim.toml") -> None:
    model = load_model(resolve(config_path, cfg.sim.robot))
    station = load_station(resolve(config_path, cfg.sim.station))
    world = World(station, model, cfg.sim.model_error, cfg.sim.stage, cfg.sim.start_station,
                  seal_failures=cfg.sim.seal_failures, patient=cfg.sim.patient, force_sensor=cfg.sim.force_sensor)
    stop = threading.Event()
    stop_on_signals(stop)
    node = Node(SERVICE, cfg.bus, make_clock(cfg.sim.clock), settings=SESSION_SETTINGS)
    svc: SimService | None = None
    link: threading.Thread | None = None
    try:
        svc = SimService(cfg, node, world)
        svc.declare()
        link = threading.Thread(target=svc.run_link, args=(stop,), name="sim-stage-link", daemon=True)
        link.start()
        node.announce()
        log.info("world simulator up (prefix %s, station %s, stage link timeout %.3f s)", cfg.bus.prefix,
                 cfg.sim.start_station, cfg.sim.stage.link_timeout_s)
        svc.run(stop)
    finally:
        stop.set()
        if svc is not None:
            svc.close_link()  # ends the link thread (its channel closes)
        if link is not None:
            link.join(timeout=2.0)
        if svc is not None:
            svc.undeclare()
        node.close()
        log.info("world simulator stopped")
