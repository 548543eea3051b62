"""The result of reading a recording: recovered messages, channels, metadata and what was lost."""

from __future__ import annotations

from dataclasses import dataclass, field

from . import schemas
from .recorder import RECORDER_META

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
