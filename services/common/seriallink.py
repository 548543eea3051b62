"""One serial controller link on the shared line protocol: numbered exchanges, failure count, latch, back-off."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Protocol, TypeVar

import serial

from services.common.lineproto import SEQ_MOD, Line, LineBuffer, ProtocolError, decode_line, encode_line

log = logging.getLogger(__name__)

T = TypeVar("T")

# The write timeout only guards against a port that never drains; pyserial also raises it when this process
# merely did not run for a while after writing, so it is far above the host's stalls.
WRITE_TIMEOUT_S = 0.5
PORT_ERRORS: tuple[type[Exception], ...] = (OSError, serial.SerialException)


class ExchangeFailed(RuntimeError):
    """No valid reply to one exchange within the reply timeout (or no port to send it on)."""


# What opening a link (the port and the handshake) may fail with.
LINK_ERRORS: tuple[type[Exception], ...] = (*PORT_ERRORS, ExchangeFailed, ProtocolError)


class LinkSettings(Protocol):
    """The fields every serial backend config has (motors, stage, tool-head board)."""

    @property
    def port(self) -> str: ...
    @property
    def baud(self) -> int: ...
    @property
    def reply_timeout_s(self) -> float: ...
    @property
    def max_failures(self) -> int: ...
    @property
    def reconnect_interval_s(self) -> float: ...


class SerialLink:
    """One command line out, one reply line in per exchange, each with a fresh sequence number.

    A reply with another sequence number (a late answer to an earlier command) or a line that does not
    decode is skipped; the exchange fails when no valid reply arrives within `reply_timeout_s`, and the
    input is flushed to resynchronise on the next line. `request` counts failures: `max_failures` failed
    exchanges in a row latch a fault (the controller stops answering, or answers garbage), and so does a
    lost port, which is reopened every `reconnect_interval_s`. The fault stays latched until `clear`;
    reopening only repeats the handshake, nothing moves on the link's own initiative. docs/motor-protocol.md
    ("Timing, timeouts and resynchronisation") has the rules.
    """

    def __init__(self, name: str, cfg: LinkSettings, handshake: Callable[[], None],
                 on_latch: Callable[[], None] | None = None) -> None:
        self.name = name  # "motor controller": the start of every fault text
        self.cfg = cfg
        self.handshake = handshake  # runs on every (re)opened port; raises one of LINK_ERRORS to refuse it
        self.on_latch = on_latch  # called at every latch (the backend forgets what the controller was doing)
        self.port: serial.Serial | None = None
        self.seq = 0
        self.failures = 0
        self.garbage = 0  # undecodable lines during the current run of failed exchanges
        self.fault: str | None = None
        self.next_try = 0.0
        self._lines = LineBuffer()
        self.stats = {"exchanges": 0, "timeouts": 0, "garbage_lines": 0, "stale_replies": 0, "reconnects": 0,
                      "late_reads": 0}

    # --- the port ---------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port and run the handshake; raises (one of LINK_ERRORS) and leaves the port to `close`."""
        # Short reads, looped until the exchange's deadline: the deadline is overshot by a quarter at most.
        self.port = serial.Serial(self.cfg.port, self.cfg.baud, timeout=self.cfg.reply_timeout_s / 4,
                                  write_timeout=max(WRITE_TIMEOUT_S, self.cfg.reply_timeout_s))
        self.port.reset_input_buffer()
        self._lines.clear()
        self.failures = self.garbage = 0
        self.handshake()

    def connect(self) -> bool:
        """Open at start-up; a failure latches "<name> on <port> not reachable"."""
        try:
            self.open()
        except LINK_ERRORS as exc:
            self.latch(f"{self.name} on {self.cfg.port} not reachable: {exc}")
            self.close()
            return False
        return True

    def close(self) -> None:
        if self.port is not None:
            with contextlib.suppress(*PORT_ERRORS):
                self.port.close()
        self.port = None

    @property
    def connected(self) -> bool:
        """The port is open and the last exchange was answered."""
        return self.port is not None and not self.failures

    def reconnect_if_due(self) -> None:
        if time.monotonic() < self.next_try:
            return
        self.close()
        try:
            self.open()
        except LINK_ERRORS as exc:
            log.debug("reconnect to %s failed: %s", self.cfg.port, exc)
            self.close()
            self.next_try = time.monotonic() + self.cfg.reconnect_interval_s
            return
        self.stats["reconnects"] += 1
        log.warning("%s on %s reconnected (fault stays latched until clear_fault)", self.name, self.cfg.port)

    # --- exchanges --------------------------------------------------------------------------------
    def exchange(self, cmd: str, *args: object) -> Line:
        """Send one command and return its reply line; raises ExchangeFailed, or a port error."""
        port = self.port
        if port is None:
            raise ExchangeFailed("not connected")
        self.seq = (self.seq + 1) % SEQ_MOD
        seq = self.seq
        self.stats["exchanges"] += 1
        port.write(encode_line(seq, cmd, *args))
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
                line = decode_line(raw)
            except ProtocolError as exc:
                bad += 1
                self.stats["garbage_lines"] += 1
                log.debug("garbage from %s skipped (%s): %r", self.name, exc, raw[:80])
                continue
            if line.seq != seq:
                self.stats["stale_replies"] += 1
                continue
            self.failures = self.garbage = 0
            return line
        # Resynchronise: whatever partial line is buffered belongs to nothing we are waiting for.
        port.reset_input_buffer()
        self._lines.clear()
        self.failures += 1
        self.garbage += bad
        if not bad:
            self.stats["timeouts"] += 1
        what = f"{bad} undecodable line(s) and no valid reply" if bad else "no reply"
        raise ExchangeFailed(f"{cmd}: {what} within {self.cfg.reply_timeout_s * 1e3:.0f} ms")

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

    def failed_text(self, exc: Exception) -> str:
        kind = "answers garbage" if self.garbage else "stopped answering"
        return f"{self.name} {kind}: {self.failures} failed exchanges, last: {exc}"

    # --- the latched fault ------------------------------------------------------------------------
    def latch(self, text: str) -> None:
        if self.fault is None:
            log.error("%s", text)
            self.fault = text[:1000]
        if self.on_latch is not None:
            self.on_latch()

    def quiet(self) -> bool:
        """While a communication fault is latched, talk to the controller only every reconnect interval,
        so the control loop keeps its rate."""
        return (self.fault is not None and self.failures > 0 and self.port is not None
                and time.monotonic() < self.next_try)

    def request(self, cmd: str, *args: object, parse: Callable[[Line], T]) -> T | None:
        """One exchange whose reply `parse` turns into a value; None if it failed.

        Communication failures are counted and latch the fault, never raise; what `parse` raises besides
        ProtocolError (the backend's refusal of an `ERR` reply) propagates.
        """
        if self.port is None:
            self.reconnect_if_due()
            if self.port is None:
                self.latch(f"{self.name} on {self.cfg.port} disconnected")
                return None
        try:
            return parse(self.exchange(cmd, *args))
        except PORT_ERRORS as exc:
            self.close()
            self.latch(f"serial port {self.cfg.port} lost: {exc}")
        except ExchangeFailed as exc:
            if self.failures >= self.cfg.max_failures:
                self.latch(self.failed_text(exc))
            else:
                log.log(logging.DEBUG if self.fault else logging.WARNING, "%s exchange failed (%d/%d): %s",
                        self.name, self.failures, self.cfg.max_failures, exc)
        except ProtocolError as exc:
            self.failures += 1
            self.latch(f"{self.name} sent an invalid state: {exc}")
        if self.fault is not None:
            # Latched: the next attempt only after the interval, counted from the end of this (slow) one.
            self.next_try = time.monotonic() + self.cfg.reconnect_interval_s
        return None

    def clear(self, send_clear: Callable[[], bool]) -> bool:
        """Clear the latch if `send_clear` (the controller's CLR exchange) succeeds; a lost port is
        reopened at once first. Otherwise the fault stays (or the new one that the attempt latched)."""
        if self.port is None:
            self.next_try = 0.0
            self.reconnect_if_due()
        self.failures = self.garbage = 0
        saved, self.fault = self.fault, None
        ok = send_clear()
        if not ok:
            self.fault = self.fault or saved
        return ok


class OnSerialLink:
    """What a backend on a `SerialLink` shows of it: the latched fault, the exchange counts; and its end."""

    link: SerialLink

    @property
    def fault(self) -> str | None:
        return self.link.fault

    @property
    def stats(self) -> dict[str, int]:
        return self.link.stats

    def disconnect(self) -> None:
        self.link.close()
