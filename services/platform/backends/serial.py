"""A real 3-axis stage controller on a serial port (pyserial), on the shared line protocol ("Stage controller")."""

from __future__ import annotations

import contextlib
import logging
import math
import time

import serial

from services.common import lineproto as lp
from services.platform import protocol as sp
from services.platform.config import SerialBackendConfig

from . import Goto, Move, Refused, StageBackend, StageCommand, StageReading, Stop

log = logging.getLogger(__name__)

# ERR codes of a refused GOTO -> the service's error codes.
ERR_CODES = {"DISABLED": "disabled", "ESTOP": "estop", "FAULT": "fault", "ARGS": "bad_request", "LIMIT": "out_of_range",
             "BUSY": "busy"}


class ExchangeFailed(RuntimeError):
    pass


class SerialStageBackend(StageBackend):
    """One command line out, one reply line in per exchange, each with a fresh sequence number.

    Stale replies and undecodable lines are skipped; no valid reply within `reply_timeout_s` fails the
    exchange (input flushed). `max_failures` failures in a row latch a fault; a lost port latches a fault and
    is reopened every `reconnect_interval_s`. Faults stay latched until `clear_fault`; the stage holds.
    Stations and soft limits are the host's: the controller only knows positions on its own axes.
    """

    def __init__(self, cfg: SerialBackendConfig) -> None:
        self.cfg = cfg
        self.stations = {s.name: s for s in cfg.stations}
        self.station = cfg.stations[0].name
        self.port: serial.Serial | None = None
        self.seq = 0
        self.failures = 0
        self.garbage = 0
        self.fault: str | None = None
        self.st = sp.StageState(0, "0", (0, 0, 0), (0, 0, 0))
        self.connected = False
        self._fresh = False
        self._lines = lp.LineBuffer()
        self._next_try = 0.0
        self.stats = {"exchanges": 0, "timeouts": 0, "garbage_lines": 0, "stale_replies": 0, "reconnects": 0}

    # --- connection -------------------------------------------------------------------------------
    def connect(self) -> None:
        try:
            self._open()
        except (OSError, serial.SerialException, ExchangeFailed, lp.ProtocolError) as exc:
            self._latch(f"stage controller on {self.cfg.port} not reachable: {exc}")
            self._close()
            return
        # The station is where the stage is: the nearest nominal position.
        pos = self._position()
        self.station = min(self.stations, key=lambda n: math.dist(self.stations[n].position_mm, pos))

    def _open(self) -> None:
        self.port = serial.Serial(self.cfg.port, self.cfg.baud, timeout=self.cfg.reply_timeout_s / 4,
                                  write_timeout=self.cfg.reply_timeout_s)
        self.port.reset_input_buffer()
        self._lines.clear()
        hi = self._exchange("HELLO")
        if hi.cmd != "HI" or len(hi.args) < 2 or hi.args[0] != str(sp.VERSION) or hi.args[1] != str(sp.AXES):
            raise ExchangeFailed(f"controller says {hi.cmd} {' '.join(hi.args)}, want HI {sp.VERSION} {sp.AXES}")
        self._state_of(self._exchange("WDT", self.cfg.controller_watchdog_ms))
        self.connected = True
        log.info("stage controller on %s: firmware %s, link timeout %d ms", self.cfg.port,
                 " ".join(hi.args[2:]) or "?", self.cfg.controller_watchdog_ms)

    def _close(self) -> None:
        if self.port is not None:
            with contextlib.suppress(OSError, serial.SerialException):
                self.port.close()
        self.port = None
        self.connected = False

    def disconnect(self) -> None:
        self._close()

    def _reconnect_if_due(self) -> None:
        if time.monotonic() < self._next_try:
            return
        self._close()
        try:
            self._open()
        except (OSError, serial.SerialException, ExchangeFailed, lp.ProtocolError) as exc:
            log.debug("reconnect to %s failed: %s", self.cfg.port, exc)
            self._close()
            self._next_try = time.monotonic() + self.cfg.reconnect_interval_s
            return
        self.stats["reconnects"] += 1
        self.failures = 0
        log.warning("stage controller on %s reconnected (fault stays latched until clear_fault)", self.cfg.port)

    # --- exchanges --------------------------------------------------------------------------------
    def _latch(self, text: str) -> None:
        if self.fault is None:
            log.error("%s", text)
            self.fault = text[:1000]

    def _exchange(self, cmd: str, *args: object) -> lp.Line:
        port = self.port
        if port is None:
            raise ExchangeFailed("not connected")
        self.seq = (self.seq + 1) % lp.SEQ_MOD
        seq = self.seq
        self.stats["exchanges"] += 1
        port.write(lp.encode_line(seq, cmd, *args))
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        bad = 0
        while (raw := self._lines.readline(port, deadline)) is not None:
            try:
                line = lp.decode_line(raw)
            except lp.ProtocolError:
                bad += 1
                self.stats["garbage_lines"] += 1
                continue
            if line.seq != seq:
                self.stats["stale_replies"] += 1
                continue
            self.failures = 0
            self.garbage = 0
            return line
        port.reset_input_buffer()  # resynchronise on the next line
        self._lines.clear()
        self.failures += 1
        self.garbage += bad
        if not bad:
            self.stats["timeouts"] += 1
        what = f"{bad} undecodable line(s) and no valid reply" if bad else "no reply"
        raise ExchangeFailed(f"{cmd}: {what} within {self.cfg.reply_timeout_s * 1e3:.0f} ms")

    def _state_of(self, line: lp.Line) -> sp.StageState:
        if line.cmd == "ERR":
            code = line.args[0] if line.args else "?"
            raise Refused(ERR_CODES.get(code, "refused"), f"the stage controller refused: ERR {code}")
        self.st = sp.parse_stage_state(line)
        self._fresh = True
        return self.st

    def _command(self, cmd: str, *args: object, refusals: bool = False) -> bool:
        """One exchange answered by a state; failures latch faults, refusals raise only if asked to."""
        if self.port is None:
            self._reconnect_if_due()
            if self.port is None:
                self._latch(f"stage controller on {self.cfg.port} disconnected")
                return False
        elif self.fault is not None and self.failures and time.monotonic() < self._next_try:
            return False  # a latched link fault: talk only every reconnect interval, keep the loop's rate
        try:
            self._state_of(self._exchange(cmd, *args))
            return True
        except Refused as exc:
            if refusals:
                raise
            self._latch(f"stage controller refused {cmd}: {exc}")
        except (OSError, serial.SerialException) as exc:
            self._close()
            self._next_try = time.monotonic() + self.cfg.reconnect_interval_s
            self._latch(f"serial port {self.cfg.port} lost: {exc}")
        except ExchangeFailed as exc:
            if self.failures >= self.cfg.max_failures:
                kind = "answers garbage" if self.garbage else "stopped answering"
                self._latch(f"stage controller {kind}: {self.failures} failed exchanges, last: {exc}")
                self._next_try = time.monotonic() + self.cfg.reconnect_interval_s
            else:
                log.warning("stage exchange failed (%d/%d): %s", self.failures, self.cfg.max_failures, exc)
        except lp.ProtocolError as exc:
            self.failures += 1
            self._latch(f"stage controller sent an invalid state: {exc}")
        return False

    # --- geometry ---------------------------------------------------------------------------------
    def _position(self) -> list[float]:
        return [v / 1000.0 for v in self.st.position_um]

    def _check_target(self, target: list[float], station: str, what: str) -> None:
        s = self.stations[station]
        for i, (t, lo, hi) in enumerate(zip(target, self.cfg.min_mm, self.cfg.max_mm, strict=True)):
            if not lo <= t <= hi:
                raise Refused("out_of_range", f"{what} ends at {t:.3f} mm on axis {'xyz'[i]}, outside the soft "
                              f"limits [{lo}, {hi}] mm")
            if abs(t - s.position_mm[i]) > s.travel_mm[i] + 1e-9:
                raise Refused("out_of_range", f"{what} ends {t - s.position_mm[i]:+.3f} mm from station "
                              f"{station!r} on axis {'xyz'[i]}, beyond the travel +/-{s.travel_mm[i]} mm")

    def _go(self, target: list[float], speed: float) -> float:
        um = [round(t * 1000.0) for t in target]
        self._fresh = False
        self._command("GOTO", *um, max(1, round(speed * 1000.0)), refusals=True)
        if not self._fresh:
            raise Refused("unreachable", f"the stage controller did not take the command ({self.fault or 'no reply'})")
        return math.dist(self._position(), target) / speed

    # --- interface --------------------------------------------------------------------------------
    def read_state(self) -> StageReading:
        if not self._fresh:
            self._command("Q")
        self._fresh = False
        st = self.st
        pos = self._position()
        nominal = self.stations[self.station].position_mm
        return StageReading(
            station=self.station, offset_mm=[p - n for p, n in zip(pos, nominal, strict=True)],
            velocity_mm_s=[v / 1000.0 for v in st.velocity_um_s], moving=st.has(sp.MOVING),
            enabled=st.has(sp.ENABLED), fault=self.fault or st.fault_text(),
            connected=self.port is not None and not self.failures, info=dict(self.stats),
        )

    def send_command(self, cmd: StageCommand) -> float:
        if isinstance(cmd, Stop):
            self._command("STOP")
            return 0.0
        if isinstance(cmd, Goto):
            if cmd.station not in self.stations:
                raise Refused("unknown_station", f"unknown station {cmd.station!r}; stations: {sorted(self.stations)}")
            target = list(self.stations[cmd.station].position_mm)
            self._check_target(target, cmd.station, f"goto {cmd.station}")
            duration = self._go(target, self.cfg.transfer_speed_mm_s)
            self.station = cmd.station
            return duration
        assert isinstance(cmd, Move)
        target = [p + d for p, d in zip(self._position(), cmd.delta_mm, strict=True)]
        self._check_target(target, self.station, f"move {list(cmd.delta_mm)}")
        return self._go(target, cmd.speed_mm_s)

    def estop(self) -> None:
        self._command("ESTOP")

    def enable(self) -> None:
        self._command("EN")

    def disable(self) -> None:
        self._command("DIS")

    def clear_fault(self) -> None:
        if self.port is None:
            self._next_try = 0.0
            self._reconnect_if_due()
        self.failures = 0
        self.garbage = 0
        saved, self.fault = self.fault, None
        if not self._command("CLR"):
            self.fault = self.fault or saved
