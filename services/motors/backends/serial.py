"""A real motor controller on a serial port (pyserial), speaking docs/motor-protocol.md."""

from __future__ import annotations

import logging

from services.common.seriallink import PORT_ERRORS, ExchangeFailed, OnSerialLink, SerialLink
from services.motors import protocol as pr
from services.motors.config import Axis, SerialBackendConfig

from . import BackendState, MotorBackend

log = logging.getLogger(__name__)


class Refused(RuntimeError):
    """The controller answered ERR: it is not in the state the service believes, which is a fault."""


class SerialBackend(OnSerialLink, MotorBackend):
    """The motor controller on a `SerialLink` (services/common/seriallink.py): one exchange per cycle.

    Every failure of the link (no reply, garbage, a lost port) and every refusal latches a fault until
    `clear_fault`; nothing moves on its own, not after a reconnect either.
    """

    def __init__(self, cfg: SerialBackendConfig, axes: list[Axis]) -> None:
        super().__init__(axes)
        self.cfg = cfg
        self.n = len(axes)
        self.link = SerialLink("motor controller", cfg, self._handshake, on_latch=self._at_rest)
        self.last: pr.ControllerState = pr.ControllerState(0, "0", (0,) * self.n, (0,) * self.n)
        self._fresh = False

    # --- connection -------------------------------------------------------------------------------
    def connect(self) -> None:
        self.link.connect()

    def _handshake(self) -> None:
        hello = self.link.exchange("HELLO")
        if hello.cmd != "HI" or len(hello.args) < 2 or hello.args[0] != str(pr.VERSION):
            raise ExchangeFailed(f"controller speaks {hello.cmd} {' '.join(hello.args)}, want HI {pr.VERSION}")
        if int(hello.args[1]) != self.n:
            raise ExchangeFailed(f"controller has {hello.args[1]} motors, config has {self.n}")
        wdt = self.link.exchange("WDT", self.cfg.controller_watchdog_ms)
        if wdt.cmd == "ERR":
            raise ExchangeFailed(f"controller refused WDT: ERR {' '.join(wdt.args)}")
        self._state_of(wdt)
        log.info("motor controller on %s: protocol %s, firmware %s", self.cfg.port, hello.args[0],
                 " ".join(hello.args[2:]) or "?")

    def _at_rest(self) -> None:
        """A latched fault: the controller was told to stop (or cannot move), so nothing is shown moving."""
        self.last = pr.ControllerState(self.last.flags & ~pr.MOVING, self.last.fault, self.last.positions,
                                       (0,) * self.n)

    # --- exchanges --------------------------------------------------------------------------------
    def _state_of(self, line: pr.Line) -> pr.ControllerState:
        if line.cmd == "ERR":
            raise Refused(" ".join(line.args) or "?")
        st = pr.parse_state(line, self.n)
        self.last = st
        return st

    def _command(self, cmd: str, *args: object) -> bool:
        """One exchange that must answer with a state; failures count towards the fault, never raise."""
        try:
            return self.link.request(cmd, *args, parse=self._state_of) is not None
        except Refused as exc:
            self.link.latch(f"motor controller refused {cmd} ({exc}){self._fault_detail()}")
            return False

    def _fault_detail(self) -> str:
        """The controller's own fault (one Q exchange), to say why it refused: e.g. its link deadman."""
        try:
            text = self._state_of(self.link.exchange("Q")).fault_text()
        except (ExchangeFailed, Refused, pr.ProtocolError):
            return ""
        except PORT_ERRORS:
            return ""
        return f": {text}" if text else ""

    # --- interface --------------------------------------------------------------------------------
    def _send(self, target_steps: list[int], duration_s: float) -> None:
        if self.link.quiet():
            return
        self._command("MOVE", max(1, round(duration_s * 1e6)), "L", 0, *target_steps)
        self._fresh = True  # this cycle has talked: read_state reports that reply (or the failure) as is

    def read_state(self) -> BackendState:
        if not self._fresh and not self.link.quiet():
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
        self.link.clear(lambda: self._command("CLR"))
        self._fresh = False
        self.resync()
