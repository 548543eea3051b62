"""The schema and encoding of every channel the recorder writes, derived from the topic registry."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from functools import cache
from typing import Any

import msgspec

from services.common.messages import json_schema
from services.interfaces import topics

from . import foxglove_msgs

log = logging.getLogger(__name__)

# Channel kinds (the `kind` entry of every channel's metadata).
SAMPLE = "sample"
LIVELINESS = "liveliness"
QUERY = "query"
KINDS = (SAMPLE, LIVELINESS, QUERY)
# A view computed by the recorder from raw samples (Foxglove's schemas): never replayed onto the bus.
DERIVED = "derived"

UNKNOWN_SCHEMA = "cruciswab.Unknown"
LIVELINESS_SCHEMA = "cruciswab.LivelinessEvent"


class LivelinessEvent(msgspec.Struct, forbid_unknown_fields=True):
    """One liveliness change: a token `key` appeared (`put`) or went away (`delete`)."""

    key: str
    kind: str


@dataclass(frozen=True)
class ChannelSpec:
    """How one key is written to MCAP: schema (name, encoding, data) and message encoding."""

    schema_name: str
    schema_encoding: str  # "jsonschema", or "" for a channel without schema
    schema_data: bytes
    message_encoding: str  # "json", "jpeg", "png" or "application/octet-stream"
    typ: Any = None  # the msgspec type that decodes it, None when unknown
    note: str = ""


def suffix_of(topic: str, prefix: str) -> str:
    p = prefix.rstrip("/") + "/"
    return topic[len(p):] if topic.startswith(p) else topic


def sniff(payload: bytes) -> str:
    """Message encoding of a payload on a key the registry does not know."""
    if payload[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if payload[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    try:
        json.loads(payload)
    except ValueError:
        return "application/octet-stream"
    return "json"


def spec_for(topic: str, prefix: str, kind: str = SAMPLE, first_payload: bytes = b"") -> ChannelSpec:
    """The channel spec of a concrete key (its first payload decides the encoding of unknown keys)."""
    if kind == LIVELINESS:
        return _spec_of_type(LIVELINESS_SCHEMA, LivelinessEvent)
    suffix = suffix_of(topic, prefix)
    t = topics.lookup(suffix)
    if t is not None and t.encoding != "json":
        return ChannelSpec("", "", b"", t.encoding)
    typ = None if t is None else (t.type if kind == SAMPLE or t.kind is topics.Kind.QUERY else None)
    if typ is not None:
        return _spec_of_type(topics.schema_name(typ), typ)
    note = f"no message type registered for {suffix!r} ({kind}): permissive schema"
    log.warning("record: %s", note)
    enc = sniff(first_payload) if first_payload else "json"
    if enc != "json":
        return ChannelSpec("", "", b"", enc, note=note)
    return ChannelSpec(UNKNOWN_SCHEMA, "jsonschema", b"{}", "json", note=note)


@cache
def _spec_of_type(name: str, typ: Any) -> ChannelSpec:
    data = json.dumps(json_schema(typ), sort_keys=True).encode()
    return ChannelSpec(name, "jsonschema", data, "json", typ=typ)


def type_for_schema(name: str) -> Any:
    """The msgspec type of a schema name written by the recorder, or None (unknown)."""
    if name == LIVELINESS_SCHEMA:
        return LivelinessEvent
    if name in foxglove_msgs.TYPES:
        return foxglove_msgs.TYPES[name]
    return topics.by_type_name(name)


@cache
def decoder_for_schema(name: str) -> msgspec.json.Decoder[Any] | None:
    typ = type_for_schema(name)
    return msgspec.json.Decoder(typ) if typ is not None else None
