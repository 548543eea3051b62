"""The suction cup and the tip force sensor on one thread, and the cup's place in the safety chain.

Stop category (IEC 60204-1): the suction is a holding function, not a motion, and it is never stopped by
the safety chain. An e-stop latches it with the pump and the vent exactly as they are (letting a swab go
in the throat is worse than holding it) and `on`, `vent` and `off` are refused with `estop` until the
operator's clear on `<prefix>/safety/clear` (which changes nothing else). A silent commanding client
(deadman) is reported in tool/status and changes nothing.
Nothing is ever sent to the device on the service's own initiative: not at start, not after a restart,
a reconnect, a fault or an e-stop. docs/toolhead.md has the whole behaviour.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time

import numpy as np
import zenoh

from services.common.bus import Node, RequestFailed
from services.common.latch import ClearIntake, outcome
from services.common.messages import Sequencer
from services.common.rate import RateTimer
from services.common.runtime import ThrottledLog
from services.common.safety import SafetyInputs
from services.interfaces.safety import ClearLatch, ClearLatchReply
from services.interfaces.toolhead import ForceReading, SuctionCmd, SuctionCommand, SuctionReply, SuctionState

from .backends import SensorError, ToolReading, ToolSensor
from .config import VisionParams
from .health import Health
from .link import DeviceLink

log = logging.getLogger(__name__)

MAX_COMMAND_BYTES = 4096  # a suction command is ~150 bytes; anything near this is not one
NEEDS_CLIENT = (SuctionCmd.ON, SuctionCmd.VENT)  # they change what the cup holds
CLIENT_QUERY_S = 0.3


class SuctionLoop:
    """Commands and readings on one thread, so the board sees one request at a time."""

    def __init__(self, p: VisionParams, node: Node, sensor: ToolSensor, health: Health, safety: SafetyInputs) -> None:
        self.p, self.node, self.sensor, self.health, self.safety = p, node, sensor, health, safety
        self.deadman = safety.deadman
        self.keys = node.keys
        self.commands: queue.Queue[zenoh.Query] = queue.Queue(maxsize=64)
        self.clears: queue.Queue[zenoh.Query] = queue.Queue(maxsize=8)  # the operator's (safety/clear)
        self.clear_intake = ClearIntake(node, log)
        self.link = DeviceLink("sensor", "reading", sensor.connect, sensor.disconnect, (SensorError,),
                               health.set_sensor, p.reading_timeout_s)
        self.latch: str | None = None  # the e-stop fault while latched
        self.client: str | None = None  # the commanding client: the last whose on/vent was applied
        self.last: ToolReading | None = None
        self._silent: str | None = None
        self._su_seq, self._f_seq, self._rep_seq = Sequencer(), Sequencer(), Sequencer()
        self._bad_reading = ThrottledLog(log, "tool-head reading rejected")

    def run(self, stop: threading.Event) -> None:
        timer = RateTimer(self.p.sensor_rate_hz, stop)
        try:
            while timer.wait():
                now = time.monotonic()
                self.link.ready(now)
                # Clears before the e-stop: one received in this very cycle is newer than any clear's decision.
                self._serve_clears()
                self._take_estop()
                self._serve_queued()
                r = self.link.poll(now, self.sensor.read)
                if r is not None and not (math.isfinite(r.pressure_kpa) and math.isfinite(r.force_n)):
                    self._bad_reading(f"pressure {r.pressure_kpa} kPa, force {r.force_n} N")
                    r = None
                if r is not None:
                    self.last = r
                    self.health.sensor_ok()
                    self._publish(r)
                self._report()
        finally:
            while not self.commands.empty():
                q = self.commands.get_nowait()
                self.node.reply_error(q, None, "shutdown", "tool head stopping")
                q.drop()
            while not self.clears.empty():
                self.clear_intake.refuse(self.clears.get_nowait(), None, "shutdown",
                                         "tool head stopping; nothing was cleared")
            self.link.close()  # closes the device only: the pump and the vent stay as they are

    # --- safety -----------------------------------------------------------------------------------
    def _take_estop(self) -> None:
        got = self.safety.take_estop()
        if got is None:
            return
        source = got[1]
        if self.latch is None:
            held = "unknown" if self.last is None else f"pump {'on' if self.last.pump_on else 'off'}, " \
                                                       f"vent {'open' if self.last.vent_open else 'closed'}"
            log.warning("e-stop (%s): suction latched and holding (%s, unchanged)", source, held)
        self.latch = f"suction: e-stop by {source}; holding, on/vent/off refused until the operator's clear"

    def _report(self) -> None:
        silent = self.deadman.check(self.client) if self.client is not None else None
        if (silent is None) != (self._silent is None):
            if silent is not None:
                log.warning("commanding %s; the suction holds (pump unchanged)", silent)
            else:
                log.info("commanding client %r is back", self.client)
        self._silent = silent
        self.health.set_suction(self.latch, self.client, silent)

    # --- commands ---------------------------------------------------------------------------------
    def _serve_queued(self) -> None:
        while True:
            try:
                q = self.commands.get_nowait()
            except queue.Empty:
                return
            size = len(q.payload.to_bytes()) if q.payload is not None else 0
            if size > MAX_COMMAND_BYTES:
                self.node.reply_error(q, None, "too_large", f"suction command of {size} bytes "
                                      f"(limit {MAX_COMMAND_BYTES}); nothing was done")
                q.drop()
                continue
            self.node.serve(q, SuctionCommand, self._command)

    def _command(self, req: SuctionCommand) -> SuctionReply:
        self._take_estop()  # an e-stop that arrived while this command waited refuses it
        if self.latch is not None:
            raise RequestFailed("estop", self.latch)
        if req.cmd in NEEDS_CLIENT and not self.safety.client_alive(req.client, CLIENT_QUERY_S):
            raise RequestFailed("no_client", f"client {req.client!r} has no liveliness token at "
                                f"{self.keys.alive(req.client)}: declare one before commanding the suction")
        if not self.link.connected:
            raise RequestFailed("sensor_fault", f"suction board not connected ({self.health.sensor_fault()})")
        try:
            applied = self.sensor.send(req.cmd)
        except SensorError as exc:
            self.health.set_sensor(f"sensor: {exc}")
            raise RequestFailed("sensor_fault", str(exc)) from exc
        self.deadman.beat(req.client)
        if req.cmd in NEEDS_CLIENT:
            self.client = req.client
        if applied.reading is not None:
            self.last = applied.reading
        log.info("suction %s (client %s): pump %s, vent %s", req.cmd.value, req.client, applied.pump_on,
                 applied.vent_open)
        return self._reply(req, applied.pump_on, applied.vent_open, applied.reading)

    def _serve_clears(self) -> None:
        """The operator's clears: the latch goes only with the board answering, so the reply can confirm the
        state; the pump and the vent are never touched. An e-stop of the same cycle latches again at once."""
        done: list[tuple[zenoh.Query, ClearLatch, str | None, str, ToolReading | None]] = []
        while True:
            try:
                q = self.clears.get_nowait()
            except queue.Empty:
                break
            req = self.clear_intake.take(q)
            if req is None:
                continue
            before, error = self.latch, self.clear_intake.asserted() or ""
            r = self.last if self.last is not None else self._first_reading()
            if error:  # the e-stop source is still held: the latch stays, nothing else is looked at
                log.info("suction clear by %s refused: %s", req.client, error)
            elif not self.link.connected or r is None:
                error = (f"sensor_fault: cannot confirm the tool head's state (no reading from the board: "
                         f"{self.health.sensor_fault()})" + ("; the e-stop latch stays" if before else ""))
            elif before is not None and not req.dry_run:  # a dry run only asks: the latch stays
                log.info("suction e-stop latch cleared by %s (pump %s, vent %s unchanged)", req.client, r.pump_on,
                         r.vent_open)
                self.latch = None
            done.append((q, req, before, error, r))
        if not done:
            return
        self._take_estop()
        self._report()
        for q, req, before, error, r in done:
            self.clear_intake.send(q, self._clear_reply(req, before, error, r))

    def _clear_reply(self, req: ClearLatch, before: str | None, error: str, r: ToolReading | None) -> ClearLatchReply:
        kpa = None if r is None else float(np.clip(r.pressure_kpa, -200, 1000))
        status = "estop" if self.latch is not None else "sensor_fault" if error.startswith("sensor_fault") else "ok"
        return ClearLatchReply(
            id=req.id, stamp_ns=self.node.clock.now_ns(), seq=0, device="vision", status=status, latched_reason=before,
            measured_ns=None if r is None else r.stamp_ns, moving=False, pump_on=None if r is None else r.pump_on,
            vent_open=None if r is None else r.vent_open, pressure_kpa=kpa,
            sealed=None if kpa is None else kpa <= self.p.seal_threshold_kpa, **outcome(req, before, self.latch, error),
        )

    def _first_reading(self) -> ToolReading | None:
        """Just after a (re)start nothing has been read yet: read now, for up to `reading_timeout_s`, so a
        clear sent the moment the token appears is answered with the measured state, not refused."""
        deadline = time.monotonic() + self.p.reading_timeout_s
        while self.last is None and time.monotonic() < deadline:
            now = time.monotonic()
            r = self.link.poll(now, self.sensor.read)
            if r is not None and math.isfinite(r.pressure_kpa) and math.isfinite(r.force_n):
                self.last = r
                self.health.sensor_ok()
                self._publish(r)
            elif r is None:
                time.sleep(1.0 / self.p.sensor_rate_hz)  # the sensor loop's own pace while it waits
        return self.last

    def _reply(self, req: SuctionCommand, pump: bool, vent: bool, r: ToolReading | None) -> SuctionReply:
        kpa = None if r is None else float(np.clip(r.pressure_kpa, -200, 1000))
        return SuctionReply(
            id=req.id, stamp_ns=self.node.clock.now_ns(), seq=self._rep_seq.next(), cmd=req.cmd, pump_on=pump,
            vent_open=vent, estop=self.latch is not None, pressure_kpa=kpa,
            sealed=None if kpa is None else kpa <= self.p.seal_threshold_kpa,
            measured_stamp_ns=None if r is None else r.stamp_ns,
        )

    # --- readings ---------------------------------------------------------------------------------
    def _publish(self, r: ToolReading) -> None:
        kpa = float(np.clip(r.pressure_kpa, -200, 1000))
        self.node.publish(self.keys.tool_suction_state, SuctionState(
            stamp_ns=r.stamp_ns, seq=self._su_seq.next(), pressure_kpa=kpa, sealed=kpa <= self.p.seal_threshold_kpa,
            pump_on=r.pump_on, vent_open=r.vent_open, estop=self.latch is not None,
        ))
        self.node.publish(self.keys.tool_force, ForceReading(
            stamp_ns=r.stamp_ns, seq=self._f_seq.next(), force_n=float(np.clip(r.force_n, -1000, 1000))))
