"""An emulated tool-head board on a pseudo-terminal (a test fake): pump, vent, pressure and force sensors."""

from __future__ import annotations

import math
import time
from pathlib import Path

from services.common import lineproto as pr

from .motor_emulator import MotorEmulator

PUMP_ON, VENT_OPEN, SENSOR_FAULT = 0x01, 0x02, 0x10


class ToolheadEmulator(MotorEmulator):
    """The motor emulator's pty, framing and failure modes ("normal", "silent", "garbage") with the
    tool-head commands of docs/motor-protocol.md instead of motors.

    `sealed` says whether something sits on the cup; `force_n` is the force on the tip. `frozen`
    freezes the sensors (the board keeps answering, the sample age grows). `refuse` makes PUMP and
    VENT answer `ERR <refuse>`. `power_cycle()` restarts the board (its power-up state: pump off, vent
    closed); `unplug()` / `replug()` (with `link`) pull and reconnect its cable while it stays powered.
    """

    def __init__(self, mode: str = "normal", after: int = 0, link: Path | None = None) -> None:
        self.pump = False
        self.vent = False
        self.sealed = False
        self.force_n = 0.0
        self.frozen = False
        self.refuse: str | None = None
        self.pressure_kpa = 0.0
        self._t = time.monotonic()
        self._sample_t = self._t
        self._sample = (0.0, 0.0)
        self._samples = 0
        super().__init__(n=0, mode=mode, after=after, link=link)

    def power_cycle(self) -> None:
        """The board restarts: pump off, vent closed, ambient pressure, sample counter from zero."""
        with self.lock:
            self.pump = self.vent = False
            self.pressure_kpa = 0.0
            self._sample, self._samples = (0.0, self.force_n), 0

    def valve_commands(self, since: int = 0) -> list[str]:
        """The PUMP and VENT commands received from index `since` of `commands` on."""
        return [c for c in self.commands[since:] if c in ("PUMP", "VENT")]

    def _physics(self, now: float) -> None:
        dt, self._t = now - self._t, now
        if self.vent:
            target, tau = 0.0, 0.05
        elif self.pump:
            target, tau = (-60.0, 0.15) if self.sealed else (-3.0, 0.05)
        else:
            target, tau = 0.0, 3.0 if self.sealed else 0.05
        self.pressure_kpa += (target - self.pressure_kpa) * (1.0 - math.exp(-dt / tau))
        if not self.frozen:
            self._sample_t, self._sample = now, (self.pressure_kpa, self.force_n)
            self._samples = (self._samples + 1) % pr.SEQ_MOD

    def _ts(self, now: float) -> tuple[object, ...]:
        flags = (PUMP_ON if self.pump else 0) | (VENT_OPEN if self.vent else 0)
        kpa, n = self._sample
        age_ms = round((now - self._sample_t) * 1000)
        return ("TS", f"{flags:02X}", round(kpa * 1000), round(n * 1000), age_ms, self._samples)

    def _execute(self, line: pr.Line, now: float) -> tuple[object, ...]:
        c, a = line.cmd, line.args
        self._physics(now)
        if c in ("PUMP", "VENT"):
            self.commands.append(c)
            if len(a) != 1 or a[0] not in ("0", "1"):
                return ("ERR", "ARGS")
            if self.refuse:
                return ("ERR", self.refuse)
            if c == "PUMP":
                self.pump = a[0] == "1"
            else:
                self.vent = a[0] == "1"
            return self._ts(now)
        if c == "TQ":
            self.commands.append(c)
            return self._ts(now)
        return super()._execute(line, now)
