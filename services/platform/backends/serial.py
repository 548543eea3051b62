"""A real 3-axis stage controller on a serial port (pyserial), on the shared line protocol ("Stage controller")."""

from __future__ import annotations

import logging
import math

from services.common import lineproto as lp
from services.common.seriallink import ExchangeFailed, OnSerialLink, SerialLink
from services.platform import protocol as sp
from services.platform.config import SerialBackendConfig

from . import Goto, Move, Path, Refused, Servo, StageBackend, StageCommand, StageReading, Stop

log = logging.getLogger(__name__)

# ERR codes of a refused GOTO -> the service's error codes.
ERR_CODES = {"DISABLED": "disabled", "ESTOP": "estop", "FAULT": "fault", "ARGS": "bad_request", "LIMIT": "out_of_range",
             "BUSY": "busy"}


class SerialStageBackend(OnSerialLink, StageBackend):
    """The stage controller on a `SerialLink` (services/common/seriallink.py): one exchange per cycle.

    A failing link (no reply, garbage, a lost port) latches a fault until `clear_fault`; the stage holds.
    Stations and soft limits are the host's: the controller only knows positions on its own axes.
    """

    def __init__(self, cfg: SerialBackendConfig) -> None:
        self.cfg = cfg
        self.stations = {s.name: s for s in cfg.stations}
        self.station = cfg.stations[0].name
        self.link = SerialLink("stage controller", cfg, self._handshake)
        self.st = sp.StageState(0, "0", (0, 0, 0), (0, 0, 0))
        self._fresh = False

    # --- connection -------------------------------------------------------------------------------
    def connect(self) -> None:
        if not self.link.connect():
            return
        # The station is where the stage is: the nearest nominal position.
        pos = self._position()
        self.station = min(self.stations, key=lambda n: math.dist(self.stations[n].position_mm, pos))

    def _handshake(self) -> None:
        hi = self.link.exchange("HELLO")
        if hi.cmd != "HI" or len(hi.args) < 2 or hi.args[0] != str(sp.VERSION) or hi.args[1] != str(sp.AXES):
            raise ExchangeFailed(f"controller says {hi.cmd} {' '.join(hi.args)}, want HI {sp.VERSION} {sp.AXES}")
        wdt = self.link.exchange("WDT", self.cfg.controller_watchdog_ms)
        if wdt.cmd == "ERR":
            raise ExchangeFailed(f"controller refused WDT: ERR {' '.join(wdt.args)}")
        self._state_of(wdt)
        log.info("stage controller on %s: firmware %s, link timeout %d ms", self.cfg.port,
                 " ".join(hi.args[2:]) or "?", self.cfg.controller_watchdog_ms)

    # --- exchanges --------------------------------------------------------------------------------
    def _state_of(self, line: lp.Line) -> sp.StageState:
        if line.cmd == "ERR":
            code = line.args[0] if line.args else "?"
            raise Refused(ERR_CODES.get(code, "refused"), f"the stage controller refused: ERR {code}")
        self.st = sp.parse_stage_state(line)
        self._fresh = True
        return self.st

    def _command(self, cmd: str, *args: object, refusals: bool = False, poll: bool = False) -> bool:
        """One exchange answered by a state; failures latch faults, refusals raise only if asked to.

        A poll (the keepalive) is skipped while a communication fault is latched, except every reconnect
        interval; commands are always attempted (an ESTOP may still reach a controller whose replies are lost).
        """
        if poll and self.link.quiet():
            return False
        try:
            return self.link.request(cmd, *args, parse=self._state_of) is not None
        except Refused as exc:
            if refusals:
                raise
            self.link.latch(f"stage controller refused {cmd}: {exc}")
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
    def failing(self) -> bool:
        return self.link.failures > 0 and self.link.fault is None

    def read_state(self) -> StageReading:
        if not self._fresh:
            self._command("Q", poll=True)
        self._fresh = False
        st = self.st
        pos = self._position()
        nominal = self.stations[self.station].position_mm
        return StageReading(
            station=self.station, offset_mm=[p - n for p, n in zip(pos, nominal, strict=True)],
            velocity_mm_s=[v / 1000.0 for v in st.velocity_um_s], moving=st.has(sp.MOVING),
            enabled=st.has(sp.ENABLED), fault=self.fault or st.fault_text(),
            connected=self.link.connected, info=dict(self.stats),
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
        if isinstance(cmd, Path):
            # The line protocol has no path: a GOTO replaces the motion in progress, with no documented
            # junction speed or speed cap for the rest of the way. Run as stop-and-go moves it would be a
            # different motion than asked for, so it is refused (docs/platform.md "Paths").
            raise Refused("unsupported", "the serial stage controller cannot blend a path (docs/motor-protocol.md "
                          "'Stage controller' has no such command): send the segments as consecutive moves")
        if isinstance(cmd, Servo):
            # The line protocol has no streaming setpoint mode: a GOTO per cycle replaces the motion with a
            # fresh rest-to-rest profile, with no velocity feed-forward and no documented interpolation, which
            # is not a servo (docs/platform.md "Servo").
            raise Refused("unsupported", "the serial stage controller has no servo (streamed setpoint) mode "
                          "(docs/motor-protocol.md 'Stage controller'): run the sampling guarded (moves)")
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
        self.link.clear(lambda: self._command("CLR"))
