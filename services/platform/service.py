"""The base-stage service: a paced control thread owning the backend, fed by a command thread over Zenoh."""

from __future__ import annotations

import logging
import queue
import threading
import time

import msgspec
import zenoh

from services.common.bus import Node, RequestFailed
from services.common.cadence import StateCadence, WakingTimer
from services.common.clock import make_clock
from services.common.encoding import json_encoding
from services.common.inbox import Inbox
from services.common.keys import Keys
from services.common.messages import CodecError, ErrorBody, ErrorReply, decode, encode, peek_id
from services.common.runtime import ThrottledLog, control_thread, stop_on_signals
from services.common.safety import ALIVE, SafetyInputs
from services.interfaces.platform import BaseReply, BaseRequest, BaseState

from .backends import BackendContext, StageBackend, Stop, backend_type, create_backend
from .clearing import Applied, Clears
from .config import PlatformConfig
from .controller import MOTION, Controller
from .servo import SetpointIntake

log = logging.getLogger(__name__)

SERVICE = "platform"
# After the last cycle that moved or changed anything, the loop and base/state stay at the control rate this
# long: the first at-rest state and those stamped after that cycle's events go out at once.
REST_TAIL_S = 0.1


class WakingSafety(SafetyInputs):
    """The shared safety inputs, whose e-stop callback also wakes a control loop resting between cycles."""

    def __init__(self, wake: threading.Event, node: Node, deadman_s: float, cycle_s: float) -> None:
        super().__init__(node, deadman_s, log, cycle_s=cycle_s)
        self.wake = wake

    def on_estop(self, sample: zenoh.Sample) -> None:
        super().on_estop(sample)  # the flag first: the woken cycle must find it
        self.wake.set()


class PlatformService:
    """Command thread: decode, check the client, hand over. Control thread: everything else, once per cycle."""

    def __init__(self, cfg: PlatformConfig, node: Node, backend: StageBackend) -> None:
        self.cfg = cfg
        self.node = node
        self.keys: Keys = node.keys
        self.backend = backend
        # Set by a command, a clear or an e-stop: a loop resting at idle_rate_hz runs its next cycle at once.
        self.wake = threading.Event()
        self.safety = WakingSafety(self.wake, node, cfg.platform.deadman_s, 1.0 / cfg.platform.rate_hz)
        self.deadman = self.safety.deadman
        self.ctl = Controller(cfg.platform, backend, node.clock, backend_type(cfg.backend))
        self.handoff: queue.SimpleQueue[tuple[zenoh.Query, BaseRequest]] = queue.SimpleQueue()
        self.clears = Clears(node, self.ctl)  # the operator's clear (safety/clear)
        self.setpoints = SetpointIntake(time.monotonic)  # base/servo, taken by the control thread
        self._rejected = ThrottledLog(log, "base request rejected")
        p = cfg.platform
        self.cadence = StateCadence(p.idle_state_hz, 1.0 / p.idle_rate_hz, REST_TAIL_S)
        self.timer: WakingTimer | None = None

    def declare(self) -> None:
        # E-stop and heartbeats raw (services/common/safety.py), then the commands and the operator's clear.
        self.safety.declare()
        # Servo setpoints raw too: the callback only records them; the control cycle decodes and checks.
        self.node.on_sample(self.keys.base_servo, self.setpoints.on_sample)
        self.node.queryable(self.keys.base_cmd, "cmd")
        self.node.queryable(self.keys.safety_clear, "clear")

    # --- command thread -------------------------------------------------------------------------
    def run_commands(self, stop: threading.Event) -> None:
        inbox = Inbox(self.node, {"cmd": self._on_query, "clear": self._on_clear, ALIVE: self.safety.on_token},
                      log)
        while not stop.is_set():
            inbox.pump(0.1)
        self.wake.set()  # a resting control loop notices the stop at once

    def _on_clear(self, query: zenoh.Query) -> None:
        self.clears.submit(query)
        self.wake.set()

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = decode(payload, BaseRequest)
        except CodecError as exc:
            self.reply_error(query, peek_id(payload), exc.code, str(exc))
            return
        if req.cmd in MOTION:
            if req.client is None:
                self.reply_error(query, req.id, "no_client", f"{req.cmd.value} needs `client`: the commanding "
                                 "client's name, whose heartbeat the stage's deadman follows")
                return
            if not self.safety.client_alive(req.client):
                self.reply_error(query, req.id, "no_client", f"client {req.client!r} has no liveliness token at "
                                 f"{self.keys.alive(req.client)}: declare one (and heartbeat) before commanding motion")
                return
        if req.client is not None:
            self.deadman.beat(req.client)
        self.handoff.put((query, req))
        self.wake.set()

    def reply_error(self, query: zenoh.Query, rid: str | None, code: str, message: str) -> None:
        """An error reply; the log line is throttled (a client repeating a bad request must not flood it)."""
        self._rejected(f"{rid}: {code}: {message}")
        err = ErrorReply(id=rid, error=ErrorBody(code=code, message=message[:1024]), stamp_ns=self.node.clock.now_ns(),
                         seq=self.node.seq(f"{self.keys.base_cmd}#err"))
        try:
            query.reply_err(msgspec.json.encode(err), encoding=json_encoding(ErrorReply))
        finally:
            query.drop()

    # --- control thread -------------------------------------------------------------------------
    def control_loop(self, stop: threading.Event) -> None:
        """As runtime.run_paced, at the control rate while active and at idle_rate_hz at rest (woken at once
        by a command, a clear or an e-stop); however it ends, `stop` is set and the stage brought to rest."""
        p = self.cfg.platform
        self.timer = timer = WakingTimer(p.rate_hz, p.idle_rate_hz, stop, self.wake)
        try:
            while timer.wait(idle=self.cadence.resting):
                self._cycle(timer.overruns)
        finally:
            stop.set()
            try:
                self._shutdown()
            except Exception as exc:
                log.error("final stop failed: %s", exc)
            log.info("control loop stopped (%d overruns, %d wakes at rest, %d states at rest not published)",
                     timer.overruns, timer.woken, self.cadence.skipped)

    def _cycle(self, overruns: int) -> None:
        ctl = self.ctl
        clears: list[Applied] = []
        took = False
        try:
            # Clears before the e-stop: one received in this very cycle is newer than any clear's decision.
            clears = self.clears.apply()
            estop = self.safety.take_estop()
            if estop is not None:
                ctl.estop(*estop)
            while True:
                try:
                    query, req = self.handoff.get_nowait()
                except queue.Empty:
                    break
                took = True
                try:
                    ctl.apply(req, query)
                except RequestFailed as exc:
                    self.reply_error(query, req.id, exc.code, str(exc))
                except Exception as exc:
                    log.exception("applying %s %s failed", req.cmd.value, req.id)
                    self.reply_error(query, req.id, "internal", f"{type(exc).__name__}: {exc}")
            ctl.watch(self.deadman.check)
            ctl.servo_cycle(self.setpoints.take())
            ctl.cycle()
        except Exception as exc:  # a backend bug or I/O error must stop the stage, not the loop
            log.exception("control cycle failed")
            ctl.set_fault(f"control cycle failed: {type(exc).__name__}: {exc}")
        stamp = self.node.clock.now_ns()
        state = ctl.state(stamp, 0, self.cfg.platform.rate_hz, overruns)  # its seq once it is published
        # Active: a motion, a moving stage, replies waiting for rest, a request, clear or event in this cycle,
        # or a link exchange failing (the loss is then counted at the control rate, as while moving).
        active = (ctl.motion is not None or state.moving or bool(ctl.parked or ctl.out or ctl.events or clears)
                  or took or self.backend.failing())
        if self.cadence.due(active, _rest_key(state)):
            state.seq = self.node.seq(self.keys.base_state)
            self.node.publish(self.keys.base_state, state)
        events, ctl.events = ctl.events, []
        for ev in events:
            ev.seq = self.node.seq(self.keys.base_events)
            self.node.publish(self.keys.base_events, ev)
        out, ctl.out = ctl.out, []
        for token, rep in out:
            self._send(token, rep)
        self.clears.answer(clears, state)

    def _send(self, query: zenoh.Query, rep: BaseReply) -> None:
        rep.seq = self.node.seq(self.keys.base_cmd)
        try:
            query.reply(query.key_expr, encode(rep), encoding=json_encoding(type(rep)))
        except CodecError as exc:
            log.error("reply %s is invalid: %s", rep.id, exc)
        finally:
            query.drop()

    def _shutdown(self) -> None:
        """Controlled stop (the controller also stops when our keepalive ends); nobody waits forever on us."""
        try:
            self.backend.send_command(Stop())
        except Exception as exc:
            log.error("final stop failed: %s", exc)
        pending = [q for q, _ in self._drain()] + [p.token for p in self.ctl.parked]
        if self.ctl.motion is not None:
            pending += [q for q, _ in self.ctl.motion.waiters]
        for q in pending:
            self.reply_error(q, None, "shutdown", "the platform service is stopping")
        self.clears.close()

    def _drain(self) -> list[tuple[zenoh.Query, BaseRequest]]:
        items = []
        while True:
            try:
                items.append(self.handoff.get_nowait())
            except queue.Empty:
                return items


def _rest_key(st: BaseState) -> tuple[object, ...]:
    """Everything a state says but its stamp, seq and counters: a change is published at once."""
    return (st.status, st.station, st.offset_mm, st.velocity_mm_s, st.moving, st.active_cmd_id, st.active_client,
            st.fault, st.estop_ns, st.connected)


def main(cfg: PlatformConfig, config_path: str = "configs/platform.toml") -> None:
    stop = threading.Event()
    stop_on_signals(stop)
    node = Node(SERVICE, cfg.bus, make_clock(cfg.platform.clock))
    backend: StageBackend | None = None
    try:
        backend = create_backend(cfg.backend, BackendContext(node.session, node.keys))
        backend.connect()
        svc = PlatformService(cfg, node, backend)
        svc.declare()
        with control_thread("platform-control", svc.control_loop, stop):
            node.announce()
            log.info("platform service up: %s backend, %.0f Hz, deadman %.3f s, prefix %s (config %s)",
                     backend_type(cfg.backend), cfg.platform.rate_hz, cfg.platform.deadman_s, cfg.bus.prefix,
                     config_path)
            svc.run_commands(stop)
    finally:
        stop.set()
        if backend is not None:
            backend.disconnect()
        node.close()
        log.info("platform service stopped")
