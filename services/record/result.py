"""The result of reading a recording: recovered messages, channels, metadata and what was lost."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import msgspec

from . import schemas
from .sink import RECORDER_META

MAX_ERRORS_LISTED = 20


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str = ""
    schema_encoding: str = ""
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.metadata.get("kind", schemas.SAMPLE)


@dataclass
class RecordedMessage:
    """One recorded sample, liveliness change or query body, in file (= receive) order."""

    topic: str
    kind: str  # "sample", "liveliness" or "query"
    data: bytes
    log_time: int  # receive time at the recorder, ns
    publish_time: int  # source stamp (payload `stamp_ns`), or the receive time
    sequence: int
    channel_id: int
    encoding: str  # MCAP message encoding
    zenoh_encoding: str = ""
    valid: bool = True
    error: str = ""


@dataclass
class ReadResult:
    """Everything recoverable from one file, and an account of what could not be recovered."""

    path: str
    messages: list[RecordedMessage] = field(default_factory=list)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    lost_messages: int = 0  # messages known to be lost (message indexes of lost chunks, or the statistics)
    lost_unknown: bool = False  # data was lost whose message count cannot be known (e.g. a cut last chunk)
    lost_bytes: int = 0
    chunks_ok: int = 0
    chunks_lost: int = 0
    salvaged: int = 0  # messages read from the complete prefix of a truncated last chunk
    invalid: int = 0  # messages that do not decode into their channel's type (kept, with `valid=False`)
    complete: bool = False  # the file ends with a footer
    not_mcap: bool = False

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def recorder(self) -> dict[str, str]:
        return next((m for n, m in self.metadata if n == RECORDER_META), {})

    @property
    def prefix(self) -> str:
        return self.recorder.get("prefix", "swab")

    def summary(self) -> str:
        lost = f"{self.lost_messages}{'+ (unknown)' if self.lost_unknown else ''}"
        return (f"{self.path}: {len(self.messages)} messages on {len(self.channels)} channels recovered "
                f"({self.chunks_ok} chunks), {self.chunks_lost} chunks lost, {lost} messages lost, "
                f"{self.lost_bytes} bytes unreadable, {self.invalid} invalid, {self.salvaged} salvaged")

    def error(self, text: str) -> None:
        if len(self.errors) < MAX_ERRORS_LISTED:
            self.errors.append(text)
        elif len(self.errors) == MAX_ERRORS_LISTED:
            self.errors.append("... (more errors not listed)")


def validate(res: ReadResult) -> None:
    """Mark every message that does not decode into its channel's type (`valid=False`, `error`)."""
    for m in res.messages:
        ch = res.channels[m.channel_id]
        try:
            if m.encoding == "json":
                dec = schemas.decoder_for_schema(ch.schema_name)
                if dec is not None:
                    dec.decode(m.data)
                else:
                    msgspec.json.decode(m.data)
            elif m.encoding == "jpeg" and m.data[:2] != b"\xff\xd8":
                raise ValueError("not a JPEG image")
        except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as exc:
            m.valid, m.error = False, f"{ch.schema_name or m.encoding}: {exc}"
            res.invalid += 1
            res.error(f"message {m.sequence} on {m.topic} (log_time {m.log_time}) does not decode as "
                      f"{ch.schema_name or m.encoding}: {exc}")


def stats_of(res: ReadResult) -> dict[str, Any]:
    """Per-topic counts of a result (for `swab replay --check` and tests)."""
    out: dict[str, int] = {}
    for m in res.messages:
        out[m.topic] = out.get(m.topic, 0) + 1
    return {"messages": len(res.messages), "per_topic": out, "lost_messages": res.lost_messages,
            "lost_unknown": res.lost_unknown, "invalid": res.invalid, "errors": list(res.errors)}
