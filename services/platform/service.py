"""The base-stage service: a paced control thread owning the backend, fed by a command thread over Zenoh."""

from __future__ import annotations

import logging
import queue
import threading

import msgspec
import zenoh

from services.common.bus import Node, RequestFailed
from services.common.clock import make_clock
from services.common.encoding import json_encoding
from services.common.inbox import Inbox
from services.common.keys import Keys
from services.common.messages import CodecError, ErrorBody, ErrorReply, decode, encode, peek_id
from services.common.runtime import ThrottledLog, control_thread, run_paced, stop_on_signals
from services.common.safety import ALIVE, SafetyInputs
from services.interfaces.platform import BaseReply, BaseRequest

from .backends import BackendContext, StageBackend, Stop, backend_type, create_backend
from .clearing import Applied, Clears
from .config import PlatformConfig
from .controller import MOTION, Controller

log = logging.getLogger(__name__)

SERVICE = "platform"

class PlatformService:
    """Command thread: decode, check the client, hand over. Control thread: everything else, once per cycle."""

    def __init__(self, cfg: PlatformConfig, node: Node, backend: StageBackend) -> None:
        self.cfg = cfg
        self.node = node
        self.keys: Keys = node.keys
        self.backend = backend
        self.safety = SafetyInputs(node, cfg.platform.deadman_s, log, cycle_s=1.0 / cfg.platform.rate_hz)
        self.deadman = self.safety.deadman
        self.ctl = Controller(cfg.platform, backend, node.clock, backend_type(cfg.backend))
        self.handoff: queue.SimpleQueue[tuple[zenoh.Query, BaseRequest]] = queue.SimpleQueue()
        self.clears = Clears(node, self.ctl)  # the operator's clear (safety/clear)
        self._rejected = ThrottledLog(log, "base request rejected")

    def declare(self) -> None:
        # E-stop and heartbeats raw (services/common/safety.py), then the commands and the operator's clear.
        self.safety.declare()
        self.node.queryable(self.keys.base_cmd, "cmd")
        self.node.queryable(self.keys.safety_clear, "clear")

    # --- command thread -------------------------------------------------------------------------
    def run_commands(self, stop: threading.Event) -> None:
        inbox = Inbox(self.node, {"cmd": self._on_query, "clear": self.clears.submit, ALIVE: self.safety.on_token},
                      log)
        while not stop.is_set():
            inbox.pump(0.1)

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
        run_paced(self.cfg.platform.rate_hz, stop, self._cycle, self._shutdown, log)

    def _cycle(self, overruns: int) -> None:
        ctl = self.ctl
        clears: list[Applied] = []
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
                try:
                    ctl.apply(req, query)
                except RequestFailed as exc:
                    self.reply_error(query, req.id, exc.code, str(exc))
                except Exception as exc:
                    log.exception("applying %s %s failed", req.cmd.value, req.id)
                    self.reply_error(query, req.id, "internal", f"{type(exc).__name__}: {exc}")
            ctl.watch(self.deadman.check)
            ctl.cycle()
        except Exception as exc:  # a backend bug or I/O error must stop the stage, not the loop
            log.exception("control cycle failed")
            ctl.set_fault(f"control cycle failed: {type(exc).__name__}: {exc}")
        stamp = self.node.clock.now_ns()
        state = ctl.state(stamp, self.node.seq(self.keys.base_state), self.cfg.platform.rate_hz, overruns)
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
