"""The line protocol every serial controller here speaks (docs/motor-protocol.md): framing, CRC, line reader."""

from __future__ import annotations

import binascii
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

MAX_LINE = 255  # bytes, newline included
SEQ_MOD = 65536

_TOKEN = re.compile(rb"^[A-Za-z0-9_.+\-]+$")
_CMD = re.compile(r"^[A-Z]{1,8}$")
_FAULT = re.compile(r"^([A-Z]+)(\d*)$")


class ProtocolError(ValueError):
    """A line that is not a valid protocol line; the text says why (garbage, checksum, syntax)."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF): binascii's crc_hqx."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True)
class Line:
    seq: int
    cmd: str
    args: tuple[str, ...]


def encode_line(seq: int, cmd: str, *args: object) -> bytes:
    """`<seq> <CMD> <args...> *<CRC16 hex>\\n`; the CRC covers everything before the `*`."""
    if not 0 <= seq < SEQ_MOD:
        raise ValueError(f"seq {seq} outside 0..{SEQ_MOD - 1}")
    if not _CMD.match(cmd):
        raise ValueError(f"invalid command {cmd!r}: 1-8 upper-case letters")
    body = " ".join([str(seq), cmd, *(str(a) for a in args)]).encode("ascii") + b" "
    for tok in body.split():
        if not _TOKEN.match(tok):
            raise ValueError(f"invalid token {tok!r}")
    line = body + b"*%04X\n" % crc16(body)
    if len(line) > MAX_LINE:
        raise ValueError(f"line of {len(line)} bytes exceeds {MAX_LINE}")
    return line


def decode_line(raw: bytes) -> Line:
    """Parse and verify one line (with or without its newline); ProtocolError says what is wrong."""
    data = raw.rstrip(b"\r\n")
    if len(data) >= MAX_LINE:
        raise ProtocolError(f"line too long ({len(data)} bytes)")
    star = data.rfind(b" *")
    if star < 0 or len(data) != star + 6:
        raise ProtocolError("no checksum field")
    body, cs = data[: star + 1], data[star + 2 :]
    try:
        got = int(cs, 16)
    except ValueError:
        raise ProtocolError(f"bad checksum field {cs!r}") from None
    if got != crc16(body):
        raise ProtocolError(f"checksum mismatch ({cs.decode('ascii', 'replace')} != {crc16(body):04X})")
    toks = body.split()
    if len(toks) < 2 or not all(_TOKEN.match(t) for t in toks) or not _CMD.match(toks[1].decode("ascii")):
        raise ProtocolError("syntax: expected '<seq> <CMD> [args]'")
    try:
        seq = int(toks[0])
    except ValueError:
        raise ProtocolError(f"bad sequence number {toks[0]!r}") from None
    if not 0 <= seq < SEQ_MOD:
        raise ProtocolError(f"sequence number {seq} out of range")
    return Line(seq, toks[1].decode("ascii"), tuple(t.decode("ascii") for t in toks[2:]))


def state_fields(line: Line, reply: str, n_numbers: int) -> tuple[int, str, list[int]]:
    """A state reply `<reply> <flags hex> <fault> <n integers>` -> (flags, fault code, integers)."""
    if line.cmd != reply:
        raise ProtocolError(f"expected an {reply} reply, got {line.cmd}")
    if len(line.args) != 2 + n_numbers:
        raise ProtocolError(f"{reply} reply has {len(line.args)} fields, expected {2 + n_numbers}")
    try:
        flags = int(line.args[0], 16)
        nums = [int(a) for a in line.args[2:]]
    except ValueError as exc:
        raise ProtocolError(f"{reply} reply: {exc}") from None
    return flags, line.args[1], nums


def fault_text(what: str, code: str, texts: Mapping[str, str], unit: Callable[[int], str]) -> str | None:
    """A controller's fault code in words: `0` is none; `<KIND><i>` (e.g. `DRV3`) names the unit `i`
    (0-based) with `unit(i)` in the text of its kind (`{unit}` in `texts[KIND]`; `?` without an index)."""
    if code == "0":
        return None
    m = _FAULT.match(code)
    if not m or m.group(1) not in texts:
        return f"{what} fault {code}"
    name = unit(int(m.group(2))) if m.group(2) else "?"
    return f"{what} fault {code}: " + texts[m.group(1)].format(unit=name)


class LineBuffer:
    """Bytes from a serial port cut into lines; an over-long line is cut at MAX_LINE and returned as is
    (the decoder then rejects it as garbage)."""

    def __init__(self) -> None:
        self.buf = b""

    def clear(self) -> None:
        self.buf = b""

    def readline(self, port: Any, deadline: float) -> bytes | None:
        """The next complete line, or None once the monotonic `deadline` passes."""
        while True:
            nl = self.buf.find(b"\n")
            if nl >= 0 or len(self.buf) > MAX_LINE:
                cut = nl + 1 if nl >= 0 else len(self.buf)
                line, self.buf = self.buf[:cut], self.buf[cut:]
                return line
            if time.monotonic() >= deadline:
                return None
            self.buf += port.read(max(1, port.in_waiting))
