"""The topic registry is the one source: keys, bus policies, recorder schemas, monitor dispatch and docs agree."""

from __future__ import annotations

import inspect
import json

import msgspec
import pytest
import zenoh

from services.common import bus
from services.common.keys import Keys
from services.interfaces import topics
from services.monitor.handlers import HANDLERS
from services.record import schemas

from .conftest import ROOT

KEYS = Keys("swab")


def _keys_properties() -> dict[str, str]:
    return {n: getattr(KEYS, n) for n, v in inspect.getmembers(type(KEYS)) if isinstance(v, property)}


def test_every_key_the_code_spells_is_registered() -> None:
    for name, key in _keys_properties().items():
        if key.endswith("/**"):
            continue
        assert topics.lookup(key.removeprefix("swab/")) is not None, f"Keys.{name} = {key} is not in the registry"
    assert topics.lookup("alive/motors") is topics.BY_SUFFIX["alive/*"]
    assert topics.lookup("no/such/key") is None


def test_every_registered_topic_has_a_real_type_and_schema() -> None:
    for t in topics.TOPICS:
        if t.kind is topics.Kind.TOKEN:
            continue
        typed = t.type if t.type is not None else t.reply
        assert typed is not None or t.encoding != "json", f"{t.suffix}: no type"
        for typ in (t.type, t.reply, t.header):
            if typ is None:
                continue
            name = topics.schema_name(typ)
            assert topics.by_type_name(name) is typ, name
            schema = msgspec.json.schema(typ)
            assert schema and ("$ref" in schema or "anyOf" in schema or "properties" in schema), (t.suffix, schema)


def test_every_recorded_channel_gets_a_real_json_schema() -> None:
    for t in topics.TOPICS:
        if t.kind is topics.Kind.TOKEN:
            continue
        kind = schemas.QUERY if t.kind is topics.Kind.QUERY else schemas.SAMPLE
        spec = schemas.spec_for(t.key("swab").replace("*", "x"), "swab", kind)
        if t.encoding != "json":
            assert spec.message_encoding == t.encoding and spec.schema_name == ""
            continue
        if t.type is None:  # a query whose request is only parameters: nothing to record but the key
            continue
        assert spec.schema_name == t.type_name and spec.schema_name != schemas.UNKNOWN_SCHEMA, t.suffix
        body = json.loads(spec.schema_data)
        assert body and body != {}, t.suffix
        assert schemas.type_for_schema(spec.schema_name) is t.type


def test_bus_delivery_comes_from_the_registry() -> None:
    opts = bus.publisher_options("swab/safety/estop", "swab")
    assert opts["congestion_control"] == zenoh.CongestionControl.BLOCK and opts["express"] is True
    assert bus.publisher_options("swab/safety/heartbeat", "swab")["congestion_control"] == zenoh.CongestionControl.DROP
    assert bus.publisher_options("swab/motors/state", "swab")["congestion_control"] == zenoh.CongestionControl.DROP
    assert bus.publisher_options("swab/task/events", "swab")["congestion_control"] == zenoh.CongestionControl.BLOCK
    with pytest.raises(bus.BusError, match="not in the topic registry"):
        bus.publisher_options("swab/motors/heartbeat", "swab")


def test_monitor_handles_only_registered_keys() -> None:
    for suffix in HANDLERS:
        t = topics.lookup(suffix)
        assert t is not None and t.kind is topics.Kind.SAMPLE, suffix


def test_architecture_doc_holds_the_generated_key_table() -> None:
    doc = (ROOT / "docs/ARCHITECTURE.md").read_text()
    assert topics.markdown_table() in doc, \
        "docs/ARCHITECTURE.md's key table is stale: paste `python -m services.interfaces.topics` into it"
