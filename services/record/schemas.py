"""Key suffix -> message type registry: the schema and encoding of every channel the recorder writes."""

from __future__ import annotations

import importlib
import json
import logging
from dataclasses import dataclass
from functools import cache
from typing import Any

import msgspec

from services.common.messages import json_schema

log = logging.getLogger(__name__)

# Channel kinds (the `kind` entry of every channel's metadata).
SAMPLE = "sample"
LIVELINESS = "liveliness"
QUERY = "query"
KINDS = (SAMPLE, LIVELINESS, QUERY)

# Key suffix (after `<prefix>/`) -> (module, attribute). A missing module or attribute gives the channel
# a permissive schema `{}` and a logged note, so a recording never fails because a service is unfinished.
TYPES: dict[str, tuple[str, str]] = {
    # published samples
    "kinematics/state": ("services.kinematics.messages", "KinematicsState"),
    "motors/state": ("services.motors.messages", "MotorState"),
    "motors/events": ("services.motors.messages", "MotorEvent"),
    "safety/heartbeat": ("services.interfaces.safety", "Heartbeat"),
    "safety/estop": ("services.interfaces.safety", "EStop"),
    "tool/detections": ("services.vision.messages", "Detections"),
    "tool/suction/state": ("services.vision.messages", "SuctionState"),
    "tool/force": ("services.vision.messages", "ForceReading"),
    "tool/status": ("services.vision.messages", "ToolStatus"),
    "task/state": ("services.task.messages", "TaskState"),
    "task/events": ("services.task.messages", "TaskEvent"),
    # query bodies (recorded on `query` channels)
    "kinematics/fk": ("services.kinematics.messages", "FkRequest"),
    "kinematics/ik": ("services.kinematics.messages", "IkRequest"),
    "kinematics/plan": ("services.kinematics.messages", "PlanRequest"),
    "motors/cmd": ("services.motors.messages", "MotorCommand"),
    "task/cmd": ("services.task.messages", "TaskCommand"),
    "tool/suction/cmd": ("services.vision.messages", "SuctionCommand"),
}

# Binary channels: no schema (schema id 0) and a non-JSON message encoding.
BINARY: dict[str, str] = {"tool/camera/frame": "jpeg"}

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


@cache
def _load(module: str, attr: str) -> Any:
    try:
        mod = importlib.import_module(module)
    except Exception as exc:  # an unfinished service must never stop a recording
        log.info("record: %s not importable (%s): its channels get a permissive schema", module, exc)
        return None
    typ = getattr(mod, attr, None)
    if typ is None:
        log.info("record: %s.%s does not exist: its channel gets a permissive schema", module, attr)
    return typ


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
    if suffix in BINARY:
        return ChannelSpec("", "", b"", BINARY[suffix])
    entry = TYPES.get(suffix)
    if entry is not None:
        typ = _load(*entry)
        if typ is not None:
            return _spec_of_type(f"{entry[0]}.{entry[1]}", typ)
        note = f"{entry[0]}.{entry[1]} not available: permissive schema"
    else:
        note = f"no message type registered for {suffix!r}: permissive schema"
    enc = sniff(first_payload) if first_payload else "json"
    if enc != "json":
        return ChannelSpec("", "", b"", enc, note=note)
    return ChannelSpec(UNKNOWN_SCHEMA, "jsonschema", b"{}", "json", note=note)


@cache
def _spec_of_type(name: str, typ: Any) -> ChannelSpec:
    data = json.dumps(json_schema(typ), sort_keys=True).encode()
    return ChannelSpec(name, "jsonschema", data, "json", typ=typ)


def type_for_schema(name: str) -> Any:
    """The msgspec type of a schema name written by the recorder, or None (unknown or unavailable)."""
    if name == LIVELINESS_SCHEMA:
        return LivelinessEvent
    mod, _, attr = name.rpartition(".")
    if (mod, attr) not in TYPES.values():
        return None
    return _load(mod, attr)


@cache
def decoder_for_schema(name: str) -> msgspec.json.Decoder[Any] | None:
    typ = type_for_schema(name)
    return msgspec.json.Decoder(typ) if typ is not None else None
