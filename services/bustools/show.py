"""How the bus tools show things: registry rows, decoded samples (rich JSON), raw payloads, period statistics."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from rich.console import RenderableType
from rich.json import JSON
from rich.table import Table
from rich.text import Text

from services.common.messages import CodecError, decode
from services.interfaces import topics
from services.interfaces.topics import Kind

from .watch import PeriodStats, Received


def short(name: str) -> str:
    return name.removeprefix("cruciswab.")


def type_label(t: topics.Topic) -> str:
    """`motors.MotorState`, `task.TaskCommand -> task.TaskReply`, `jpeg bytes (+ toolhead.FrameHeader)`."""
    if t.kind is Kind.TOKEN:
        return "liveliness token"
    label = short(t.type_name) if t.type is not None else (f"{t.encoding} bytes" if t.kind is Kind.SAMPLE else "—")
    if t.reply is not None:
        label += f" -> {short(topics.schema_name(t.reply))}"
    if t.header is not None:
        label += f" (+ {short(topics.schema_name(t.header))})"
    return label


@dataclass
class Row:
    """One registry key in `swab topics`, with what was seen of it live."""

    topic: topics.Topic
    key: str
    live: str  # the measured rate, token count or "serving"; "" when nothing was seen

    def as_dict(self) -> dict[str, Any]:
        t = self.topic
        return {"key": self.key, "kind": t.kind.value, "type": t.type_name or None,
                "reply": topics.schema_name(t.reply) if t.reply is not None else None,
                "publisher": t.publisher, "consumers": list(t.consumers), "rate_hz": t.rate_hz, "live": self.live}


def live_rate(stats: PeriodStats | None, count: int) -> str:
    if stats is not None:
        return f"{stats.rate_hz:.1f} Hz"
    return "1 sample" if count == 1 else ""


def topics_table(rows: list[Row], window_s: float) -> Table:
    tab = Table(title=f"topic registry (live over {window_s:g} s)", title_justify="left", expand=False)
    for name, kw in (("key", {"no_wrap": True, "style": "bold"}), ("kind", {}), ("type", {"no_wrap": True}),
                     ("publisher", {}), ("consumers", {}), ("nominal", {"justify": "right"}),
                     ("live", {"justify": "right", "no_wrap": True})):
        tab.add_column(name, **kw)
    for r in rows:
        t = r.topic
        nominal = f"{t.rate_hz:g} Hz" if t.rate_hz else ("on change" if t.kind is Kind.SAMPLE else "")
        live = Text(r.live or "—", style="green" if r.live else "dim")
        tab.add_row(r.key, t.kind.value, type_label(t), t.publisher, ", ".join(t.consumers), nominal, live)
    return tab


def decoded(r: Received, topic: topics.Topic | None) -> tuple[RenderableType, str]:
    """A sample as pretty JSON (validated by its registry type), and a note when it does not decode."""
    if topic is not None and topic.kind is Kind.TOKEN:
        return Text(f"{'+' if r.kind == 'put' else '-'} {r.key}"), ""
    if topic is not None and topic.encoding != "json":
        return binary(r, topic), ""
    note = ""
    if topic is not None and topic.type is not None:
        try:
            decode(r.payload, topic.type)
        except CodecError as exc:
            note = f"does not decode as {topic.type_name}: {exc}"
    elif topic is None:
        note = "not a key of the topic registry: shown as received"
    try:
        return JSON(r.payload.decode()), note
    except (UnicodeDecodeError, json.JSONDecodeError):
        return Text(f"<{len(r.payload)} bytes, not JSON>"), note or "not JSON"


def binary(r: Received, topic: topics.Topic) -> RenderableType:
    """A binary sample (a camera frame): its header from the attachment, and the payload's size."""
    head: RenderableType = Text("(no attachment)")
    if r.attachment is not None and topic.header is not None:
        try:
            decode(r.attachment, topic.header)
            head = JSON(r.attachment.decode())
        except (CodecError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            head = Text(f"attachment does not decode as {topics.schema_name(topic.header)}: {exc}")
    tab = Table.grid(padding=(0, 1))
    tab.add_row("header", head)
    tab.add_row("payload", Text(f"{len(r.payload)} bytes {topic.encoding}"))
    return tab


def raw_line(r: Received, topic: topics.Topic | None) -> str:
    """The payload as received, one line (binary payloads: the attachment as received and the size)."""
    if topic is not None and topic.kind is Kind.TOKEN:
        return f"{'+' if r.kind == 'put' else '-'} {r.key}"
    if (topic is not None and topic.encoding != "json") or not _is_text(r.payload):
        att = r.attachment.decode(errors="replace") if r.attachment is not None else ""
        return f"{att}\t<{len(r.payload)} bytes {r.encoding}>" if att else f"<{len(r.payload)} bytes {r.encoding}>"
    return r.payload.decode()


def _is_text(data: bytes) -> bool:
    try:
        data.decode()
    except UnicodeDecodeError:
        return False
    return True


def hz_line(key: str, stats: PeriodStats | None, nominal: float | None, window_s: float) -> str:
    nom = f" (nominal {nominal:g} Hz)" if nominal else ""
    if stats is None:
        return f"{key}: no new messages in {window_s:g} s{nom}"
    return (f"{key}: {stats.rate_hz:.2f} Hz{nom}  period min {stats.min_s * 1e3:.2f} ms  max {stats.max_s * 1e3:.2f} ms"
            f"  std {stats.std_s * 1e3:.2f} ms  n={stats.n}")
