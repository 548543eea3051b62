"""The tool-head board on a serial port: pump, vent valve, pressure and force sensors (docs/motor-protocol.md).

The line format, checksum and sequence numbers are every controller's (`services/common/lineproto.py`), the
exchanges `services/common/seriallink.py`'s; the commands are the "Tool-head commands" section of that document.
"""

from __future__ import annotations

import logging

from services.common import lineproto as pr
from services.common.seriallink import LINK_ERRORS, PORT_ERRORS, ExchangeFailed, OnSerialLink, SerialLink
from services.interfaces.toolhead import SuctionCmd

from ..config import SerialSensorConfig
from .base import Applied, BackendContext, SensorError, ToolReading, ToolSensor, valves

log = logging.getLogger(__name__)

VERSION = 1  # the protocol version a tool-head board reports in its HI reply

# TS flags (hex bit field).
PUMP_ON = 0x01
VENT_OPEN = 0x02
SENSOR_FAULT = 0x10


def parse_ts(line: pr.Line) -> tuple[int, float, float, int, int]:
    """`TS <flags> <pressure_pa> <force_mn> <age_ms> <sample>` -> (flags, kPa, N, age ms, sample counter)."""
    if line.cmd != "TS" or len(line.args) != 5:
        raise pr.ProtocolError(f"expected 'TS <flags> <pressure_pa> <force_mn> <age_ms> <sample>', got {line.cmd} "
                               f"{' '.join(line.args)}")
    try:
        flags, pa, mn, age, n = (int(line.args[0], 16), *(int(a) for a in line.args[1:]))
    except ValueError as exc:
        raise pr.ProtocolError(f"TS reply: {exc}") from None
    if age < 0 or not 0 <= n < pr.SEQ_MOD:
        raise pr.ProtocolError(f"TS reply: sample age {age} ms / counter {n} out of range")
    return flags, pa / 1000.0, mn / 1000.0, age, n


class SerialToolSensor(OnSerialLink, ToolSensor):
    """One command line out, one reply line in; stale and undecodable lines are skipped.

    A reading is stamped with the time the board took the sample (reply time minus its age); a reply that
    repeats the previous sample counter (the sensor froze while the board answers) is no new reading, so
    the service reports the sensor stale instead of presenting the old value as fresh.
    `max_failures` failed exchanges in a row raise SensorError ("stopped answering" / "answers garbage").
    """

    def __init__(self, cfg: SerialSensorConfig, ctx: BackendContext) -> None:
        self.cfg = cfg
        self.clock = ctx.clock
        # Only the exchanges: reconnecting is the tool head's DeviceLink policy (services/vision/link.py).
        self.link = SerialLink("tool-head board", cfg, self._handshake)
        self._last_sample: int | None = None

    def connect(self) -> None:
        try:
            self.link.open()
        except LINK_ERRORS as exc:
            self.disconnect()
            raise SensorError(f"tool-head board on {self.cfg.port} not reachable: {exc}") from exc
        except SensorError:
            self.disconnect()
            raise

    def _handshake(self) -> None:
        hello = self.link.exchange("HELLO")
        if hello.cmd != "HI" or not hello.args or hello.args[0] != str(VERSION):
            raise SensorError(f"tool-head board on {self.cfg.port} speaks {hello.cmd} {' '.join(hello.args)}, "
                              f"want HI {VERSION}")
        log.info("tool-head board on %s: firmware %s", self.cfg.port, " ".join(hello.args[2:]) or "?")

    def read(self) -> ToolReading | None:
        try:
            line = self._exchange("TQ")
        except ExchangeFailed as exc:
            if self.link.failures >= self.cfg.max_failures:
                raise SensorError(self.link.failed_text(exc)) from exc
            return None  # one lost reply is not yet a fault; the next cycle asks again
        flags, kpa, n, age, sample = self._ts(line, "TQ")
        # The same sample again (the sensor froze while the board answers) is not a new reading.
        if sample == self._last_sample:
            return None
        self._last_sample = sample
        stamp = self.clock.now_ns() - age * 1_000_000
        return ToolReading(pressure_kpa=kpa, force_n=n, pump_on=bool(flags & PUMP_ON),
                           vent_open=bool(flags & VENT_OPEN), stamp_ns=stamp)

    def send(self, cmd: SuctionCmd) -> Applied:
        pump, vent = valves(cmd)
        # Close the vent before the pump starts, stop the pump before the vent opens: no wasted flow.
        order = [("VENT", vent), ("PUMP", pump)] if pump else [("PUMP", pump), ("VENT", vent)]
        ts: tuple[int, float, float, int, int] | None = None
        for name, on in order:
            try:
                line = self._exchange(name, int(on))
            except ExchangeFailed as exc:
                raise SensorError(f"tool-head board: {exc}") from exc
            ts = self._ts(line, name)
        assert ts is not None
        flags, kpa, n, age, sample = ts
        got = (bool(flags & PUMP_ON), bool(flags & VENT_OPEN))
        if got != (pump, vent):
            raise SensorError(f"tool-head board reports pump {got[0]}, vent {got[1]} after {cmd.value}")
        # The reply's TS is a reading like any other: the next TQ of the same sample is not a new one.
        self._last_sample = sample
        return Applied(got[0], got[1], ToolReading(pressure_kpa=kpa, force_n=n, pump_on=got[0], vent_open=got[1],
                                                   stamp_ns=self.clock.now_ns() - age * 1_000_000))

    def _ts(self, line: pr.Line, cmd: str) -> tuple[int, float, float, int, int]:
        if line.cmd == "ERR":
            raise SensorError(f"tool-head board refused {cmd}: ERR {' '.join(line.args)}")
        try:
            out = parse_ts(line)
        except pr.ProtocolError as exc:
            raise SensorError(f"tool-head board reply to {cmd}: {exc}") from exc
        if out[0] & SENSOR_FAULT:
            raise SensorError("tool-head board reports a pressure/force sensor fault")
        return out

    # --- exchanges ------------------------------------------------------------------------------
    def _exchange(self, cmd: str, *args: object) -> pr.Line:
        try:
            return self.link.exchange(cmd, *args)
        except PORT_ERRORS as exc:
            self.link.failures = self.cfg.max_failures  # a lost port is a fault at once
            raise ExchangeFailed(f"{cmd}: serial port lost: {exc}") from exc
