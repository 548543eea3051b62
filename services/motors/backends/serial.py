"""A real motor controller on a serial port (pyserial), speaking docs/motor-protocol.md."""

from __future__ import annotations

import contextlib
import logging
import time

import serial

from services.motors import protocol as pr
from services.motors.config import Axis, SerialBackendConfig

from . import BackendState, MotorBackend

log = logging.getLogger(__name__)

WRITE_TIMEOUT_S = 0.5


class ExchangeFailed(RuntimeError):
    pass


class Refused(RuntimeError):
    """The controller answered ERR: it is not in the state the service believes, which is a fault."""


class SerialBackend(MotorBackend):
    """One command line out, one reply line in, per exchange; every exchange carries a fresh sequence number.

    A reply with another sequence number (a late answer to an earlier command) or a line that does not
    decode is skipped; the exchange fails when no valid reply arrives within `reply_timeout_s`, and the input
    is flushed to resynchronise on the next line. `max_failures` failed exchanges in a row latch a fault
    (the controller stops answering, or answers garbage). A lost port is reopened every
    `reconnect_interval_s`; the fault stays latched until `clear_fault`, and nothing moves on its own.
    """

    def __init__(self, cfg: SerialBackendConfig, axes: list[Axis]) -> None:
        super().__init__(axes)
        self.cfg = cfg
        self.n = len(axes)
        self.port: serial.Serial | None = None
        self.seq = 0
        self.failures = 0
        self.garbage = 0
        self.fault: str | None = None
        self.last: pr.ControllerState = pr.ControllerState(0, "0", (0,) * self.n, (0,) * self.n)
        self._fresh = False
        self._lines = pr.LineBuffer()
        self._next_try = 0.0
        self._attempted = False
        self.stats = {"exchanges": 0, "timeouts": 0, "garbage_lines": 0, "stale_replies": 0, "reconnects": 0,
                      "late_reads": 0}

    # --- connection -------------------------------------------------------------------------------
    def connect(self) -> None:
        try:
            self._open()
        except (OSError, serial.SerialException, ExchangeFailed) as exc:
            self._latch(f"motor controller on {self.cfg.port} not reachable: {exc}")
            self._close()

    def _open(self) -> None:
        # Short reads, looped until the exchange's deadline: the deadline is overshot by a quarter at most.
        # The write timeout only guards against a port that never drains; pyserial also raises it when this
        # process merely did not run for a while after writing, so it is far above the host's stalls.
        self.port = serial.Serial(self.cfg.port, self.cfg.baud, timeout=self.cfg.reply_timeout_s / 4,
                                  write_timeout=max(WRITE_TIMEOUT_S, self.cfg.reply_timeout_s))
        self.port.reset_input_buffer()
        self._lines.clear()
        hello = self._exchange("HELLO")
        if hello.cmd != "HI" or len(hello.args) < 2 or hello.args[0] != str(pr.VERSION):
            raise ExchangeFailed(f"controller speaks {hello.cmd} {' '.join(hello.args)}, want HI {pr.VERSION}")
        if int(hello.args[1]) != self.n:
            raise ExchangeFailed(f"controller has {hello.args[1]} motors, config has {self.n}")
        self._state_of(self._exchange("WDT", self.cfg.controller_watchdog_ms))
        log.info("motor controller on %s: protocol %s, firmware %s", self.cfg.port, hello.args[0],
                 " ".join(hello.args[2:]) or "?")

    def _close(self) -> None:
        if self.port is not None:
            with contextlib.suppress(OSError, serial.SerialException):
                self.port.close()
        self.port = None

    def disconnect(self) -> None:
        self._close()

    def _reconnect_if_due(self) -> None:
        if time.monotonic() < self._next_try:
            return
        self._close()
        try:
            self._open()
        except (OSError, serial.SerialException, ExchangeFailed) as exc:
            log.debug("reconnect to %s failed: %s", self.cfg.port, exc)
            self._close()
            self._next_try = time.monotonic() + self.cfg.reconnect_interval_s
            return
        self.stats["reconnects"] += 1
        self.failures = 0
        log.warning("motor controller on %s reconnected (fault stays latched until clear_fault)", self.cfg.port)

    # --- exchanges --------------------------------------------------------------------------------
    def _latch(self, text: str) -> None:
        if self.fault is None:
            log.error("%s", text)
            self.fault = text
        self.last = pr.ControllerState(self.last.flags & ~pr.MOVING, self.last.fault, self.last.positions,
                                       (0,) * self.n)

    def _exchange(self, cmd: str, *args: object) -> pr.Line:
        """Send one command and return its reply (ST, HI or ERR), or raise ExchangeFailed."""
        port = self.port
        if port is None:
            raise ExchangeFailed("not connected")
        self._attempted = True
        self.seq = (self.seq + 1) % pr.SEQ_MOD
        seq = self.seq
        self.stats["exchanges"] += 1
        port.write(pr.encode_line(seq, cmd, *args))
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        bad = 0
        late = False
        while True:
            raw = self._lines.readline(port, deadline)
            if raw is None and not late:  # once: a controller spewing garbage must not keep us here
                late = True
                raw = self._late_line(port)
            if raw is None:
                break
            try:
                line = pr.decode_line(raw)
            except pr.ProtocolError as exc:
                bad += 1
                self.stats["garbage_lines"] += 1
                log.debug("garbage from controller skipped (%s): %r", exc, raw[:80])
                continue
            if line.seq != seq:
                self.stats["stale_replies"] += 1
                continue
            self.failures = 0
            self.garbage = 0
            return line
        # Resynchronise: whatever partial line is buffered belongs to nothing we are waiting for.
        port.reset_input_buffer()
        self._lines.clear()
        self.failures += 1
        self.garbage += bad
        if bad:
            raise ExchangeFailed(f"{cmd}: {bad} undecodable line(s) and no valid reply within "
                                 f"{self.cfg.reply_timeout_s * 1e3:.0f} ms")
        self.stats["timeouts"] += 1
        raise ExchangeFailed(f"{cmd}: no reply within {self.cfg.reply_timeout_s * 1e3:.0f} ms")

    def _late_line(self, port: serial.Serial) -> bytes | None:
        """A line that is already in the OS buffer when the deadline has passed.

        On a busy host this process may not run for a while (hundreds of ms measured under load, see
        docs/motor-protocol.md); a reply that arrived meanwhile was in time, and a timeout then would say
        the link failed when only the host was late. A dead link still has nothing waiting here.
        """
        waiting = port.in_waiting
        if not waiting:
            return None
        self._lines.buf += port.read(waiting)
        self.stats["late_reads"] += 1
        return self._lines.readline(port, 0.0)

    def _state_of(self, line: pr.Line) -> pr.ControllerState:
        if line.cmd == "ERR":
            raise Refused(" ".join(line.args) or "?")
        st = pr.parse_state(line, self.n)
        self.last = st
        return st

    def _command(self, cmd: str, *args: object) -> bool:
        """One exchange that must answer with a state; failures count towards the fault, never raise."""
        self._attempted = False
        ok = self._try_command(cmd, *args)
        if not ok and self.fault is not None and self._attempted:
            # Latched: the next attempt only after the interval, counted from the end of this (slow) one.
            self._next_try = time.monotonic() + self.cfg.reconnect_interval_s
        return ok

    def _try_command(self, cmd: str, *args: object) -> bool:
        if self.port is None:
            self._reconnect_if_due()
            if self.port is None:
                self._latch(f"motor controller on {self.cfg.port} disconnected")
                return False
        try:
            self._state_of(self._exchange(cmd, *args))
            return True
        except Refused as exc:
            self._latch(f"motor controller refused {cmd} ({exc}){self._fault_detail()}")
        except (OSError, serial.SerialException) as exc:
            self._close()
            self._next_try = time.monotonic() + self.cfg.reconnect_interval_s
            self._latch(f"serial port {self.cfg.port} lost: {exc}")
        except ExchangeFailed as exc:
            if self.failures >= self.cfg.max_failures:
                kind = "answers garbage" if self.garbage else "stopped answering"
                self._latch(f"motor controller {kind}: {self.failures} failed exchanges, last: {exc}")
            else:
                log.log(logging.DEBUG if self.fault else logging.WARNING,
                        "motor controller exchange failed (%d/%d): %s", self.failures, self.cfg.max_failures, exc)
        except pr.ProtocolError as exc:
            self.failures += 1
            self._latch(f"motor controller sent an invalid state: {exc}")
        return False

    def _fault_detail(self) -> str:
        """The controller's own fault (one Q exchange), to say why it refused: e.g. its link deadman."""
        try:
            text = self._state_of(self._exchange("Q")).fault_text()
        except (ExchangeFailed, Refused, pr.ProtocolError, OSError, serial.SerialException):
            return ""
        return f": {text}" if text else ""

    def _quiet(self) -> bool:
        """While a communication fault is latched, talk to the controller only every reconnect interval."""
        if self.fault is None or self.port is None:
            return False
        return time.monotonic() < self._next_try

    # --- interface --------------------------------------------------------------------------------
    def _send(self, target_steps: list[int], duration_s: float) -> None:
        if self._quiet():
            return
        self._command("MOVE", max(1, round(duration_s * 1e6)), "L", 0, *target_steps)
        self._fresh = True  # this cycle has talked: read_state reports that reply (or the failure) as is

    def read_state(self) -> BackendState:
        if not self._fresh and not self._quiet():
            self._command("Q")
        self._fresh = False
        st = self.last
        fault = self.fault or st.fault_text()
        return BackendState(
            position_steps=list(st.positions), velocity_steps_s=[float(v) for v in st.velocities],
            enabled=st.has(pr.ENABLED), homing=st.has(pr.HOMING), homed=st.has(pr.HOMED), fault=fault,
            info=dict(self.stats),
        )

    def enable(self) -> None:
        self._command("EN")
        self.resync()

    def disable(self) -> None:
        self._command("DIS")
        self.resync()

    def home(self) -> None:
        self._command("HOME")
        self.resync()

    def halt(self) -> None:
        self._command("STOP")
        self._fresh = False
        self.resync()

    def estop(self) -> None:
        self._command("ESTOP")
        self._fresh = False
        self.resync()

    def clear_fault(self) -> None:
        """Clear the controller's latch; the backend's own fault clears only if the controller answers."""
        if self.port is None:
            self._next_try = 0.0
            self._reconnect_if_due()
        self.failures = 0
        self.garbage = 0
        saved, self.fault = self.fault, None
        if not self._command("CLR"):
            self.fault = self.fault or saved
        self._fresh = False
        self.resync()
