"""A recovering MCAP reader: every intact chunk of a truncated or corrupted file, and what was lost.

Records are parsed and chunks decompressed and CRC-checked by the `mcap` package. What it cannot do is
kept here: walk a damaged file record by record, resynchronise after garbage on the next plausible record,
salvage the messages of a cut last chunk, and count what was lost.
"""

from __future__ import annotations

import json
import logging
import mmap
import re
import struct
from collections.abc import Callable
from io import BytesIO
from pathlib import Path
from typing import TypeVar

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream

from .result import ChannelInfo, ReadResult, RecordedMessage, stats_of, validate
from .sink import CHANNEL_META

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK, MESSAGE_INDEX = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
STATISTICS, METADATA, DATA_END = 0x0B, 0x0C, 0x0F
KNOWN = set(range(0x01, 0x10))
_CANDIDATE = re.compile(rb"[\x02\x06\x07\x0c\x0f]")
_u32, _u64 = struct.Struct("<I"), struct.Struct("<Q")
T = TypeVar("T")


def _parse(reader: Callable[[ReadDataStream], T], body: memoryview | bytes) -> T:
    """Parse one record body with the mcap package's reader; a body that does not match exactly is bad."""
    stream = ReadDataStream(BytesIO(bytes(body)))
    try:
        rec = reader(stream)
    except EndOfFile as exc:
        raise _Bad("record body is cut short") from exc
    if stream.count != len(body):
        raise _Bad(f"record body has {len(body)} bytes, its fields {stream.count}")
    return rec


def _partial(compression: str, data: bytes) -> bytes:
    """The decompressible prefix of a cut chunk; mcap only decompresses whole chunks."""
    if compression == "":
        return data
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    if compression == "lz4":
        return bytes(lz4.frame.LZ4FrameDecompressor().decompress(data))
    raise _Bad(f"unknown compression {compression!r}")


class _Bad(Exception):
    pass


class _Scanner:
    def __init__(self, data: memoryview, res: ReadResult) -> None:
        self.b, self.n, self.res = data, len(data), res
        self.schemas: dict[int, tuple[str, str]] = {}
        self.backup: dict[int, ChannelInfo] = {}  # channel copies from metadata records
        self.last_chunk_lost = False
        self.statistics_count: int | None = None
        self.data_end = False

    # --- framing ------------------------------------------------------------------------------------
    def run(self) -> None:
        pos = 8 if bytes(self.b[:8]) == MAGIC else self._bad_magic()
        while pos < self.n:
            if self.n - pos < 9:
                self._lost_tail(pos, f"{self.n - pos} trailing bytes at offset {pos} are not a whole record")
                return
            op, length = self.b[pos], _u64.unpack_from(self.b, pos + 1)[0]
            end = pos + 9 + length
            if op not in KNOWN and op < 0x80:
                pos = self._resync(pos, f"invalid record opcode 0x{op:02x} at offset {pos}")
                continue
            if end > self.n:
                nxt = self._find(pos + 1)
                if nxt is None:
                    self._truncated(pos, op, length)
                    return
                pos = self._resync(pos, f"record at offset {pos} claims {length} bytes, past the end of the file")
                continue
            if op == FOOTER and bytes(self.b[end:end + 8]) != MAGIC:
                self._lost_tail(end, f"the closing magic after the footer is missing or cut ({self.n - end} bytes)")
                return
            try:
                if self._record(op, self.b[pos + 9:end], pos):
                    return
            except (_Bad, struct.error, UnicodeDecodeError, ValueError) as exc:
                pos = self._resync(pos, f"malformed record 0x{op:02x} at offset {pos}: {exc}")
                continue
            pos = end
        if not self.res.not_mcap or self.res.chunks_ok:
            self.res.error(f"file ends at offset {self.n} without a footer (truncated or still being written)")

    def _bad_magic(self) -> int:
        head = bytes(self.b[:8])
        self.res.not_mcap = True
        self.res.error(f"not an MCAP file: it starts with {head!r}, not the MCAP magic {MAGIC!r}")
        nxt = self._find(0)
        return self.n if nxt is None else nxt

    def _plausible(self, p: int) -> bool:
        b, n = self.b, self.n
        if p + 9 > n:
            return False
        op, length = b[p], _u64.unpack_from(b, p + 1)[0]
        if p + 9 + length > n:
            return False
        if op == CHUNK:
            if length < 40:
                return False
            c = _u32.unpack_from(b, p + 9 + 28)[0]
            if c > 8 or p + 9 + 32 + c + 8 > n:
                return False
            comp = bytes(b[p + 41:p + 41 + c])
            rl = _u64.unpack_from(b, p + 41 + c)[0]
            return comp in (b"", b"zstd", b"lz4") and 40 + c + rl == length
        if op == MESSAGE_INDEX:
            return length >= 6 and _u32.unpack_from(b, p + 11)[0] + 6 == length and (length - 6) % 16 == 0
        if op == METADATA:
            try:
                _parse(Metadata.read, b[p + 9:p + 9 + length])
            except (_Bad, struct.error, UnicodeDecodeError):
                return False
            return True
        if op == DATA_END:
            return length == 4
        return op == FOOTER and length == 20 and p + 9 + 20 + 8 == n and bytes(b[n - 8:]) == MAGIC

    def _find(self, start: int) -> int | None:
        for m in _CANDIDATE.finditer(self.b, start):
            if self._plausible(m.start()):
                return m.start()
        return None

    def _resync(self, pos: int, why: str) -> int:
        nxt = self._find(pos + 1)
        stop = self.n if nxt is None else nxt
        self.res.lost_bytes += stop - pos
        self.res.lost_unknown = True
        self.res.error(f"{why}: skipped {stop - pos} bytes to {'the end' if nxt is None else f'offset {nxt}'}")
        return stop

    def _lost_tail(self, pos: int, why: str) -> None:
        if self.data_end:
            self.res.error(f"truncated file: the summary section is cut ({why}); every message is intact")
            return
        self.res.lost_bytes += self.n - pos
        # Only a cut chunk (or message) can hold messages; a cut index or metadata record loses none.
        if pos >= self.n or self.b[pos] in (CHUNK, MESSAGE):
            self.res.lost_unknown = True
        self.res.error(f"truncated file: {why}")

    def _truncated(self, pos: int, op: int, length: int) -> None:
        have = self.n - pos - 9
        why = f"record 0x{op:02x} at offset {pos} is cut: {have} of {length} bytes present"
        if op == CHUNK:
            got = self._salvage(self.b[pos + 9:])
            why = f"last chunk at offset {pos} is cut ({have} of {length} bytes): {got} messages salvaged from it"
        self._lost_tail(pos, why)

    # --- records ------------------------------------------------------------------------------------
    def _record(self, op: int, body: memoryview, pos: int) -> bool:
        if op == CHUNK:
            self._chunk(body, pos)
        elif op == MESSAGE_INDEX:
            if self.last_chunk_lost:
                self.res.lost_messages += (len(body) - 6) // 16
        elif op in (SCHEMA, CHANNEL, MESSAGE):
            self._inner(op, body)
        elif op == METADATA:
            md = _parse(Metadata.read, body)
            self.res.metadata.append((md.name, md.metadata))
            if md.name == CHANNEL_META:
                self._backup_channel(md.metadata)
        elif op == STATISTICS:
            self.statistics_count = _u64.unpack_from(body, 0)[0]
        elif op == DATA_END:
            self.data_end = True
        elif op == FOOTER:
            self.res.complete = True
            return True
        if op != MESSAGE_INDEX:
            self.last_chunk_lost = self.last_chunk_lost and op == CHUNK
        return False

    def _chunk(self, body: memoryview, pos: int) -> None:
        chunk = _parse(Chunk.read, body)
        try:
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
            if size != chunk.uncompressed_size:
                raise _Bad(f"decompressed to {size} bytes, header says {chunk.uncompressed_size}")
            raw = stream.read(size)
        except Exception as exc:  # zstd/lz4 and mcap's CRC check raise their own error types
            self.res.chunks_lost += 1
            self.res.lost_bytes += len(body) + 9
            self.res.error(f"chunk at offset {pos} ({len(body) + 9} bytes) is corrupted: {exc}")
            self.last_chunk_lost = True
            return
        self.last_chunk_lost = False
        self.res.chunks_ok += 1
        self._records(memoryview(raw), pos)

    def _salvage(self, body: memoryview) -> int:
        """Messages from the complete prefix of a cut chunk (its CRC cannot be checked)."""
        try:
            n = _u32.unpack_from(body, 28)[0]
            comp = bytes(body[32:32 + n]).decode()
            raw = _partial(comp, bytes(body[32 + n + 8:]))
        except Exception as exc:
            log.debug("cannot salvage cut chunk: %s", exc)
            return 0
        before = len(self.res.messages)
        self._records(memoryview(raw), -1, partial=True)
        self.res.salvaged = len(self.res.messages) - before
        return self.res.salvaged

    def _records(self, raw: memoryview, pos: int, partial: bool = False) -> None:
        o, n = 0, len(raw)
        while o + 9 <= n:
            op, length = raw[o], _u64.unpack_from(raw, o + 1)[0]
            if o + 9 + length > n:
                if not partial:
                    self.res.error(f"chunk at offset {pos}: record at {o} runs past the chunk")
                return
            self._inner(op, raw[o + 9:o + 9 + length])
            o += 9 + length

    def _inner(self, op: int, body: memoryview) -> None:
        if op == MESSAGE:
            m = Message.read(ReadDataStream(BytesIO(bytes(body))), len(body))
            ch = self.res.channels.get(m.channel_id) or self._from_backup(m.channel_id)
            if ch is None:
                self.res.lost_messages += 1
                self.res.error(f"message on unknown channel {m.channel_id} (log_time {m.log_time}): "
                               "its channel record was lost")
                return
            self.res.messages.append(RecordedMessage(
                ch.topic, ch.kind, m.data, m.log_time, m.publish_time, m.sequence, m.channel_id,
                ch.message_encoding, ch.metadata.get("zenoh_encoding", "")))
        elif op == SCHEMA:
            sc = _parse(Schema.read, body)
            self.schemas[sc.id] = (sc.name, sc.encoding)
        elif op == CHANNEL:
            c = _parse(Channel.read, body)
            sname, senc = self.schemas.get(c.schema_id, ("", ""))
            if c.schema_id and not sname and c.id in self.backup:
                sname, senc = self.backup[c.id].schema_name, self.backup[c.id].schema_encoding
            self.res.channels[c.id] = ChannelInfo(c.id, c.topic, c.message_encoding, sname, senc, c.metadata)

    def _backup_channel(self, m: dict[str, str]) -> None:
        try:
            cid = int(m["id"])
            self.backup[cid] = ChannelInfo(cid, m["topic"], m["message_encoding"], m.get("schema_name", ""),
                                           m.get("schema_encoding", ""), json.loads(m.get("metadata", "{}")))
        except (KeyError, ValueError) as exc:
            self.res.error(f"malformed channel metadata record {m}: {exc}")

    def _from_backup(self, cid: int) -> ChannelInfo | None:
        ch = self.backup.get(cid)
        if ch is not None:
            self.res.channels[cid] = ch
        return ch


def read_recording(path: str | Path, check: bool = True) -> ReadResult:
    """Read every recoverable message of `path`; never raises on a bad file (problems are in `errors`)."""
    res = ReadResult(str(path))
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            if size == 0:
                res.not_mcap = True
                res.error(f"{path} is empty: not an MCAP file")
                return res
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                sc = _Scanner(memoryview(mm), res)
                try:
                    sc.run()
                finally:
                    stats_count = sc.statistics_count
                    del sc
    except OSError as exc:
        res.not_mcap = True
        res.error(f"cannot read {path}: {exc.strerror or exc}")
        return res
    if stats_count is not None and stats_count > len(res.messages):
        res.lost_messages = max(res.lost_messages, stats_count - len(res.messages))
    if res.not_mcap and res.messages:
        res.not_mcap = False
    if check:
        validate(res)
    return res


__all__ = ["ChannelInfo", "ReadResult", "RecordedMessage", "read_recording", "stats_of", "validate"]
