"""The motors service: a paced control thread owning the backend, fed by a command thread over Zenoh."""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time

from services.common import realtime
from services.common.bus import Node, RequestFailed
from services.common.cadence import StateCadence
from services.common.clock import make_clock
from services.common.inbox import Inbox
from services.common.keys import Keys
from services.common.runtime import control_thread, run_paced, stop_on_signals
from services.common.safety import ALIVE, SafetyInputs
from services.interfaces.motors import Disable, Hold, Home, MotorReply, Stop

from .backends import MotorBackend, backend_type, create_backend
from .clearing import Applied, Clears
from .config import MotorsConfig, axes
from .controller import MOTION_CMDS, Controller
from .intake import Intake, Job, settle
from .planning import Replan
from .report import measured, raw_in_motion, raw_key

log = logging.getLogger(__name__)

SERVICE = "motors"
HALTING = (Stop, Hold, Disable)  # cancel every motion command that arrived or was stamped before them
MAX_CLIENTS = 256  # clients whose last halt stamp is kept (beyond: the arrival rule alone)
# After the last cycle that moved or changed anything, states stay at the control rate this long: the
# first at-rest state and those stamped after that cycle's events (a `done`) go out at once.
REST_TAIL_S = 0.1


class MotorsService:
    def __init__(self, cfg: MotorsConfig, node: Node, backend: MotorBackend) -> None:
        self.cfg = cfg
        self.node = node
        self.keys: Keys = node.keys
        self.backend = backend
        self.safety = SafetyInputs(node, cfg.motors.deadman_s, log, cycle_s=1.0 / cfg.motors.rate_hz)
        self.deadman = self.safety.deadman
        self.ctl = Controller(cfg.motors, axes(cfg.motors), backend, node.clock)
        # The client check runs on the worker: its network query may take up to half a second.
        self.intake = Intake(node, self.ctl, self.deadman.beat, self.safety.client_alive)
        self.clears = Clears(node, self.ctl, self.intake.replier)  # the operator's clear (safety/clear)
        # Control thread: a motion command is cancelled if it arrived before this number, or if its client
        # has since had a halt applied that it stamped later (sent after it, though it may arrive first:
        # e.g. a stop sent at a higher Zenoh priority overtakes a big trajectory in transit).
        self.cut_before = 0
        self.halt_stamp: dict[str, int] = {}
        self.cycle_stats: list[float] = []  # cycle start times (monotonic), kept only when benchmarking
        # motors/state: every cycle's while anything moves or changes, `idle_state_hz` at rest.
        self.cadence = StateCadence(cfg.motors.idle_state_hz, 1.0 / cfg.motors.rate_hz, REST_TAIL_S)

    def declare(self) -> None:
        # E-stop and heartbeats raw (services/common/safety.py), then the commands and the operator's clear.
        self.safety.declare()
        self.node.queryable(self.keys.motors_cmd, "cmd")
        self.node.queryable(self.keys.safety_clear, "clear")

    # --- command thread ---------------------------------------------------------------------------
    def run_commands(self, stop: threading.Event) -> None:
        inbox = Inbox(self.node, {"cmd": self.intake.submit, "clear": self.clears.submit,
                                  ALIVE: self.safety.on_token}, log)
        while not stop.is_set():
            inbox.pump(0.05, limit=1)
            self.intake.expire()

    # --- control thread ---------------------------------------------------------------------------
    def control_loop(self, stop: threading.Event, record_cycles: bool = False) -> None:
        def cycle(overruns: int) -> None:
            if record_cycles:
                self.cycle_stats.append(time.monotonic())
            self._cycle(overruns)

        run_paced(self.cfg.motors.rate_hz, stop, cycle, self.backend.estop, log)

    def _cycle(self, overruns: int) -> None:
        stamp = self.node.clock.now_ns()  # before the e-stop check: see MotorState.estop_ns
        ctl = self.ctl
        halts = ctl.halts
        applied: list[tuple[Job, MotorReply]] = []
        clears: list[Applied] = []
        try:
            # Clears before the e-stop: one received in this very cycle is newer than any clear's decision.
            clears = self.clears.apply()
            estop = self.safety.take_estop()
            if estop is not None:
                ctl.estop(*estop)
            self._take_commands(applied)
            ctl.deadman(self.deadman, stamp)
            ctl.advance()
        except Exception as exc:  # a backend bug or I/O error must stop the motors, not the loop
            log.exception("control cycle failed")
            ctl.set_fault(f"control cycle failed: {type(exc).__name__}: {exc}")
        if ctl.halts != halts:  # e-stop, fault or deadman: nothing that arrived so far may start
            self.cut_before = self.intake.arrived + 1
        # A cycle that applied a command or a clear, or emitted an event, is always published: its replies
        # name this state (state_seq, measured_ns). The cadence decides on the controller's raw values, so a
        # state is built only when it is published (at rest 9 cycles in 10 build none).
        if not self.cadence.due(bool(applied or clears or ctl.events) or raw_in_motion(ctl), raw_key(ctl)):
            return  # nothing applied, cleared or emitted: nothing to answer either
        state = ctl.state(stamp, 0, overruns)  # its seq once it is published
        state.seq = self.node.seq(self.keys.motors_state)
        self.node.publish(self.keys.motors_state, state)
        # Acknowledged after the cycle that applied them, with what it measured (MotorReply).
        for job, rep in applied:
            rep.received_ns = job.received_ns
            settle(job.future, measured(rep, state))
        self.clears.answer(clears, state)
        events, ctl.events = ctl.events, []
        for ev in events:
            ev.seq = self.node.seq(self.keys.motors_events)
            self.node.publish(self.keys.motors_events, ev)

    def _take_commands(self, applied: list[tuple[Job, MotorReply]]) -> None:
        """Accept or reject every command handed over since the last cycle (at the cycle's start)."""
        while True:
            try:
                job = self.intake.handoff.get_nowait()
            except queue.Empty:
                return
            fut = job.future
            if not fut.running() and not fut.set_running_or_notify_cancel():
                continue  # timed out before we took it: its reply already says nothing was done
            cmd = job.prep.cmd if job.prep is not None else job.cmd
            assert cmd is not None
            try:
                if isinstance(cmd, (*MOTION_CMDS, Home)) and (
                        job.arrival < self.cut_before or cmd.stamp_ns < self.halt_stamp.get(cmd.client, -1)):
                    raise RequestFailed("cancelled", "a stop, hold or disable sent after this command, or an "
                                        "e-stop, fault or deadman stop since it arrived, came first: not started")
                if job.refused is not None or job.prep is None:
                    raise job.refused or RequestFailed("internal", "a command without a plan")
                rep = self.ctl.apply(job.prep)
            except Replan:
                self.intake.replan(job)
                continue
            except RequestFailed as exc:
                settle(fut, exc=exc)
                continue
            except Exception as exc:
                log.exception("applying %s failed", type(cmd).__name__)
                settle(fut, exc=RequestFailed("internal", f"{type(exc).__name__}: {exc}"))
                continue
            if isinstance(cmd, HALTING):
                self.cut_before = max(self.cut_before, job.arrival)
                if cmd.client in self.halt_stamp or len(self.halt_stamp) < MAX_CLIENTS:
                    self.halt_stamp[cmd.client] = max(cmd.stamp_ns, self.halt_stamp.get(cmd.client, -1))
            applied.append((job, rep))


def main(cfg: MotorsConfig, config_path: str = "configs/motors.toml") -> None:
    # The control thread gets the GIL promptly while the worker checks a big trajectory in Python: the 1 ms
    # switch interval of every real-time service (services/common/realtime.py; run_service_cli applies it).
    if sys.getswitchinterval() > realtime.SWITCH_INTERVAL_S:
        sys.setswitchinterval(realtime.SWITCH_INTERVAL_S)
    stop = threading.Event()
    stop_on_signals(stop)
    backend = create_backend(cfg.backend, axes(cfg.motors))
    backend.connect()
    node: Node | None = None
    svc: MotorsService | None = None
    try:
        node = Node(SERVICE, cfg.bus, make_clock(cfg.motors.clock))
        svc = MotorsService(cfg, node, backend)
        svc.declare()
        with control_thread("motors-control", svc.control_loop, stop):
            node.announce()
            log.info("motors service up: %s backend, %.0f Hz, prefix %s (config %s)",
                     backend_type(cfg.backend), cfg.motors.rate_hz, cfg.bus.prefix, config_path)
            svc.run_commands(stop)
    finally:
        stop.set()
        if svc is not None:
            svc.clears.close()
            svc.intake.close()
        if node is not None:
            node.close()
        backend.disconnect()
        log.info("motors service stopped")
