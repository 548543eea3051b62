"""The MCAP file of a recording: schemas and channels from the registry, chunks closed on demand."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any, BinaryIO

import msgspec
from mcap.writer import CompressionType, Writer

from . import foxglove_msgs, schemas
from .schemas import DERIVED, LIVELINESS

log = logging.getLogger(__name__)

RECORDER_META = "cruciswab.recorder"
RECORDER_END_META = "cruciswab.recorder.end"
CHANNEL_META = "cruciswab.channel"  # a copy of every channel, outside chunks, so a lost chunk loses no channel


class _Stamp(msgspec.Struct):
    stamp_ns: Any = None


_stamp_decoder = msgspec.json.Decoder(_Stamp)


def _source_stamp(data: bytes, fallback: int) -> int:
    try:
        s = _stamp_decoder.decode(data).stamp_ns
    except (msgspec.DecodeError, msgspec.ValidationError):
        return fallback
    return s if isinstance(s, int) and 0 <= s < 2**63 else fallback


class McapSink:
    """The MCAP file of a recording: one channel per (kind, key), chunks closed and flushed on demand.

    Used by the Recorder's writer thread, and directly by tests and scripts that build recordings
    without a bus. `write()` returns the bytes added to the open chunk; `flush()` closes the chunk.
    """

    def __init__(self, path: str | Path, prefix: str = "swab", meta: dict[str, str] | None = None,
                 compression: str = "zstd") -> None:
        self.path = Path(path)
        self.prefix = prefix
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        comp = CompressionType.ZSTD if compression == "zstd" else CompressionType.NONE
        self._writer = Writer(self._file, chunk_size=2**62, compression=comp)
        self._writer.start(profile="", library="cruciswab-recorder")
        self._writer.add_metadata(RECORDER_META, {"start_ns": str(time.time_ns()), "prefix": prefix, **(meta or {})})
        self._file.flush()
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.pending = 0
        self.chunks = 0
        self.closed = False

    def _channel(self, kind: str, topic: str, payload: bytes, zenc: str) -> int:
        spec = schemas.spec_for(topic, self.prefix, kind, payload)
        if spec.note:
            log.info("record: %s: %s", topic, spec.note)
        meta = {"kind": kind, "zenoh_encoding": zenc, "prefix": self.prefix}
        if spec.note:
            meta["note"] = spec.note
        return self._register(kind, topic, spec, meta)

    def _register(self, kind: str, topic: str, spec: schemas.ChannelSpec, meta: dict[str, str]) -> int:
        schema_id = 0
        if spec.schema_encoding:
            schema_id = self._schemas.get(spec.schema_name, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
                self._schemas[spec.schema_name] = schema_id
        cid = self._writer.register_channel(topic, spec.message_encoding, schema_id, meta)
        self._writer.add_metadata(CHANNEL_META, {
            "id": str(cid), "topic": topic, "message_encoding": spec.message_encoding,
            "schema_name": spec.schema_name, "schema_encoding": spec.schema_encoding,
            "metadata": json.dumps(meta)})
        self._channels[(kind, topic)] = cid
        return cid

    def write(self, kind: str, topic: str, payload: bytes, zenc: str = "", recv_ns: int | None = None,
              publish_ns: int | None = None) -> int:
        """Add one message; publish time is the payload's `stamp_ns` (else the receive time)."""
        recv = time.time_ns() if recv_ns is None else recv_ns
        cid = self._channels.get((kind, topic))
        if cid is None:
            cid = self._channel(kind, topic, payload, zenc)
        if publish_ns is None:
            publish_ns = recv if kind == LIVELINESS or payload[:1] != b"{" else _source_stamp(payload, recv)
        return self._add(cid, payload, recv, publish_ns)

    def write_derived(self, topic: str, schema_name: str, payload: bytes, recv_ns: int, publish_ns: int) -> int:
        """Add one message of a derived channel (kind `derived`, a Foxglove schema): never replayed."""
        cid = self._channels.get((DERIVED, topic))
        if cid is None:
            spec = schemas.ChannelSpec(schema_name, "jsonschema", foxglove_msgs.schema_data(schema_name), "json")
            cid = self._register(DERIVED, topic, spec, {"kind": DERIVED, "view": "foxglove", "prefix": self.prefix})
        return self._add(cid, payload, recv_ns, publish_ns)

    def _add(self, cid: int, payload: bytes, recv_ns: int, publish_ns: int) -> int:
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        self._writer.add_message(cid, log_time=recv_ns, data=payload, publish_time=publish_ns,
                                 sequence=seq & 0xFFFFFFFF)
        n = len(payload) + 31
        self.pending += n
        return n

    def flush(self) -> None:
        """Close the open chunk, write its message index and hand everything to the OS."""
        if self.pending:
            self._writer.flush()
            self.chunks += 1
            self.pending = 0

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def close(self, meta: dict[str, str] | None = None) -> None:
        """Write the end metadata, the summary and the footer."""
        if self.closed:
            return
        self.closed = True
        try:
            self.flush()
            self._writer.add_metadata(RECORDER_END_META, {"stop_ns": str(time.time_ns()), **(meta or {})})
            self._writer.finish()
        finally:
            self._file.close()


__all__ = ["CHANNEL_META", "RECORDER_END_META", "RECORDER_META", "McapSink"]
