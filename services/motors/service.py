"""The motors service: a paced control thread owning the backend, fed by a command thread over Zenoh."""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any, cast

import zenoh

from services.common.bus import Node, RequestFailed
from services.common.clock import make_clock
from services.common.deadman import Deadman
from services.common.keys import Keys
from services.common.messages import CodecError, decode
from services.common.rate import RateTimer
from services.common.runtime import stop_on_signals
from services.interfaces.safety import EStop, Heartbeat

from .backends import MotorBackend, backend_type, create_backend
from .config import MotorsConfig, axes
from .controller import MOTION_CMDS, Controller, Prepared
from .messages import Home, MotorCommand, MotorReply

log = logging.getLogger(__name__)

SERVICE = "motors"
REPLY_WAIT_S = 2.0


class Pending:
    """A prepared command handed to the control thread, which accepts or rejects it at a cycle's start."""

    def __init__(self, prep: Prepared) -> None:
        self.prep = prep
        self.done = threading.Event()
        self.reply: MotorReply | None = None
        self.error: RequestFailed | None = None
        self._lock = threading.Lock()
        self._claimed = False
        self._cancelled = False

    def claim(self) -> bool:
        with self._lock:
            if self._cancelled:
                return False
            self._claimed = True
            return True

    def cancel(self) -> bool:
        """True if cancelled before the control thread took it (so it will never be applied)."""
        with self._lock:
            if self._claimed:
                return False
            self._cancelled = True
            return True


class MotorsService:
    def __init__(self, cfg: MotorsConfig, node: Node, backend: MotorBackend) -> None:
        self.cfg = cfg
        self.node = node
        self.keys: Keys = node.keys
        self.backend = backend
        self.watchdog = Deadman(cfg.motors.heartbeat_timeout_s)
        self.ctl = Controller(cfg.motors, axes(cfg.motors), backend, node.clock)
        self.handoff: queue.SimpleQueue[Pending] = queue.SimpleQueue()
        self._estop = threading.Event()
        self._estop_lock = threading.Lock()
        self._estop_rx_ns = 0
        self._estop_payload = b""
        self._alive_prefix = self.keys.alive("")
        self.cycle_stats: list[float] = []  # cycle start times (monotonic), kept only when benchmarking

    def declare(self) -> None:
        k = self.keys
        # E-stop first, and raw: it must not wait behind the inbox. It only sets a flag.
        self.node.on_sample(k.safety_estop, self._on_estop)
        self.node.queryable(k.motors_cmd, "cmd")
        self.node.subscribe(k.safety_heartbeat, "heartbeat")
        self.node.watch_alive(k.alive_all, "alive")

    def _on_estop(self, sample: zenoh.Sample) -> None:
        with self._estop_lock:
            self._estop.set()
            self._estop_rx_ns = self.node.clock.now_ns()
            self._estop_payload = sample.payload.to_bytes()[:512]

    # --- command thread ---------------------------------------------------------------------------
    def run_commands(self, stop: threading.Event) -> None:
        dropped = 0
        while not stop.is_set():
            try:
                item = self.node.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if item.tag == "cmd":
                self.node.serve(item.item, cast(Any, MotorCommand), self.handle)
            elif item.tag == "heartbeat":
                self._on_heartbeat(item.item)
            elif item.tag == "alive":
                s: zenoh.Sample = item.item
                client = str(s.key_expr).removeprefix(self._alive_prefix)
                self.watchdog.token(client, s.kind == zenoh.SampleKind.PUT)
            if self.node.dropped != dropped:
                log.error("inbox full: %d messages dropped so far", self.node.dropped)
                dropped = self.node.dropped

    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        try:
            hb = decode(sample.payload.to_bytes(), Heartbeat)
        except CodecError as exc:
            log.warning("bad heartbeat ignored: %s", exc)
            return
        self.watchdog.beat(hb.client)

    def _client_alive(self, client: str) -> bool:
        if self.watchdog.is_alive(client):
            return True
        # The token may exist before its liveliness sample reached us: ask the network directly.
        replies = self.node.session.liveliness().get(self.keys.alive(client), timeout=0.5)
        found = any(r.ok is not None for r in replies)
        if found:
            self.watchdog.token(client, True)
        return found

    def handle(self, cmd: MotorCommand) -> MotorReply:
        """Prepare on this thread, then let the control thread accept or reject at its next cycle."""
        if isinstance(cmd, (*MOTION_CMDS, Home)) and not self._client_alive(cmd.client):
            raise RequestFailed(
                "no_client", f"client {cmd.client!r} has no liveliness token at {self.keys.alive(cmd.client)}: "
                "declare one (and send heartbeats) before commanding motion",
            )
        self.watchdog.beat(cmd.client)
        p = Pending(self.ctl.prepare(cmd))
        self.handoff.put(p)
        if not p.done.wait(REPLY_WAIT_S) and p.cancel():
            raise RequestFailed("timeout", "the control loop did not take the command in time; nothing was done")
        p.done.wait()
        if p.error is not None:
            raise p.error
        assert p.reply is not None
        p.reply.seq = self.node.seq(self.keys.motors_cmd)
        return p.reply

    # --- control thread ---------------------------------------------------------------------------
    def control_loop(self, stop: threading.Event, record_cycles: bool = False) -> None:
        timer = RateTimer(self.cfg.motors.rate_hz, stop)
        try:
            while timer.wait():
                if record_cycles:
                    self.cycle_stats.append(time.monotonic())
                self._cycle(timer.overruns)
        finally:
            stop.set()
            try:
                self.backend.estop()
            except Exception as exc:
                log.error("final stop failed: %s", exc)
            log.info("control loop stopped (%d overruns)", timer.overruns)

    def _cycle(self, overruns: int) -> None:
        stamp = self.node.clock.now_ns()  # before the e-stop check: see MotorState.estop_ns
        ctl = self.ctl
        try:
            if self._estop.is_set():
                with self._estop_lock:
                    self._estop.clear()
                    rx, payload = self._estop_rx_ns, self._estop_payload
                ctl.estop(rx, self._estop_source(payload))
            while True:
                try:
                    p = self.handoff.get_nowait()
                except queue.Empty:
                    break
                if not p.claim():
                    continue
                try:
                    p.reply = ctl.apply(p.prep)
                except RequestFailed as exc:
                    p.error = exc
                except Exception as exc:
                    log.exception("applying %s failed", type(p.prep.cmd).__name__)
                    p.error = RequestFailed("internal", f"{type(exc).__name__}: {exc}")
                finally:
                    p.done.set()
            ctl.watchdog(self.watchdog.check)
            state = ctl.cycle(stamp, self.node.seq(self.keys.motors_state), overruns)
        except Exception as exc:  # a backend bug or I/O error must stop the motors, not the loop
            log.exception("control cycle failed")
            ctl.set_fault(f"control cycle failed: {type(exc).__name__}: {exc}")
            state = ctl._state(stamp, self.node.seq(self.keys.motors_state), overruns)
        self.node.publish(self.keys.motors_state, state)
        events, ctl.events = ctl.events, []
        for ev in events:
            ev.seq = self.node.seq(self.keys.motors_events)
            self.node.publish(self.keys.motors_events, ev)

    @staticmethod
    def _estop_source(payload: bytes) -> str:
        try:
            e = decode(payload, EStop)
        except CodecError:
            return "undecodable e-stop message"
        return f"{e.source}: {e.reason}" if e.reason else e.source


def main(cfg: MotorsConfig, config_path: str = "configs/motors.toml") -> None:
    stop = threading.Event()
    stop_on_signals(stop)
    backend = create_backend(cfg.backend, axes(cfg.motors))
    backend.connect()
    node: Node | None = None
    control: threading.Thread | None = None
    try:
        node = Node(SERVICE, cfg.bus, make_clock(cfg.motors.clock))
        svc = MotorsService(cfg, node, backend)
        svc.declare()
        control = threading.Thread(target=svc.control_loop, args=(stop,), name="motors-control", daemon=True)
        control.start()
        node.announce()
        log.info("motors service up: %s backend, %.0f Hz, prefix %s (config %s)",
                 backend_type(cfg.backend), cfg.motors.rate_hz, cfg.bus.prefix, config_path)
        svc.run_commands(stop)
    finally:
        stop.set()
        if control is not None:
            control.join(timeout=5.0)
        if node is not None:
            node.close()
        backend.disconnect()
        log.info("motors service stopped")
