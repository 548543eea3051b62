"""The motor controller's line protocol (docs/motor-protocol.md): framing, checksum, state replies. Pure."""

from __future__ import annotations

from dataclasses import dataclass

# The framing (line format, CRC, sequence numbers, line reader) is shared with every serial controller.
from services.common.lineproto import (
    MAX_LINE,
    SEQ_MOD,
    Line,
    LineBuffer,
    ProtocolError,
    crc16,
    decode_line,
    encode_line,
    fault_text,
    state_fields,
)

VERSION = 1

# State flags (hex bitfield in every ST reply).
ENABLED = 0x01
MOVING = 0x02
HOMING = 0x04
HOMED = 0x08
FAULT = 0x10
ESTOP = 0x20

SHAPES = ("L", "T", "S")  # linear (constant speed), trapezoid, S-curve: see services/robot_model/profile.py

FAULT_TEXT = {
    "DRV": "driver fault (overcurrent or overtemperature) on motor {unit}",
    "STALL": "stall detected on motor {unit}",
    "WDT": "controller watchdog: no valid command from the host in time",
    "LIM": "hard limit switch on motor {unit}",
    "RESET": "controller restarted",
}


@dataclass(frozen=True)
class ControllerState:
    """An `ST` reply: flags, fault code (`0` = none, else e.g. `DRV3`), positions (steps), velocities (steps/s)."""

    flags: int
    fault: str
    positions: tuple[int, ...]
    velocities: tuple[int, ...]

    def has(self, flag: int) -> bool:
        return bool(self.flags & flag)

    def fault_text(self) -> str | None:
        return fault_text("controller", self.fault, FAULT_TEXT, lambda i: f"m{i + 1}")

    def args(self) -> tuple[object, ...]:
        return (f"{self.flags:02X}", self.fault, *self.positions, *self.velocities)


def parse_state(line: Line, n_motors: int) -> ControllerState:
    flags, fault, nums = state_fields(line, "ST", 2 * n_motors)
    return ControllerState(flags, fault, tuple(nums[:n_motors]), tuple(nums[n_motors:]))


__all__ = [
    "ENABLED", "ESTOP", "FAULT", "FAULT_TEXT", "HOMED", "HOMING", "MAX_LINE", "MOVING", "SEQ_MOD", "SHAPES", "VERSION",
    "ControllerState", "Line", "LineBuffer", "ProtocolError", "crc16", "decode_line", "encode_line", "parse_state",
]
