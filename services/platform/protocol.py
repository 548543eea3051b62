"""The stage controller's replies on the shared line protocol (docs/motor-protocol.md, "Stage controller"). Pure."""

from __future__ import annotations

from dataclasses import dataclass

from services.common.lineproto import Line, ProtocolError, fault_text, state_fields

VERSION = 1
AXES = 3

# State flags (hex bitfield in every SS reply).
ENABLED = 0x01
MOVING = 0x02
FAULT = 0x10
ESTOP = 0x20

FAULT_TEXT = {
    "DRV": "axis driver fault on axis {unit}",
    "LIM": "hard limit switch on axis {unit}",
    "FOLLOW": "following error on axis {unit}",
    "WDT": "link timeout: the host was silent while the stage moved, the controller stopped it",
    "RESET": "controller restarted",
}


@dataclass(frozen=True)
class StageState:
    """An `SS` reply: flags, fault code, positions (um) and velocities (um/s) of the x, y, z axes."""

    flags: int
    fault: str
    position_um: tuple[int, int, int]
    velocity_um_s: tuple[int, int, int]

    def has(self, flag: int) -> bool:
        return bool(self.flags & flag)

    def fault_text(self) -> str | None:
        return fault_text("stage controller", self.fault, FAULT_TEXT, lambda i: "xyz"[i] if i < AXES else "?")

    def args(self) -> tuple[object, ...]:
        return (f"{self.flags:02X}", self.fault, *self.position_um, *self.velocity_um_s)


# Bounds of the reported numbers: 100 m of travel, 10 m/s. Anything beyond is a corrupted line.
MAX_UM = 100_000_000
MAX_UM_S = 10_000_000


def parse_stage_state(line: Line) -> StageState:
    flags, fault, nums = state_fields(line, "SS", 2 * AXES)
    if not 0 <= flags <= 0xFF:
        raise ProtocolError(f"SS reply: flags {line.args[0]} out of range")
    if any(abs(v) > MAX_UM for v in nums[:AXES]) or any(abs(v) > MAX_UM_S for v in nums[AXES:]):
        raise ProtocolError(f"SS reply: numbers out of range: {nums}")
    p, v = nums[:AXES], nums[AXES:]
    return StageState(flags, fault, (p[0], p[1], p[2]), (v[0], v[1], v[2]))
