"""Zenoh encodings that name each payload's type, and the reply helpers every queryable of the bus layer uses."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import msgspec
import zenoh

from services.interfaces import topics

from .messages import ErrorReply, encode

ERROR_SCHEMA = "cruciswab.common.ErrorReply"
_BINARY = {"jpeg": zenoh.Encoding.IMAGE_JPEG, "png": zenoh.Encoding.IMAGE_PNG}


@functools.cache
def json_encoding(typ: Any) -> zenoh.Encoding:
    """`application/json;cruciswab.<domain>.<Type>`: any Zenoh client sees what a payload is and how to read it."""
    if typ is ErrorReply:
        return zenoh.Encoding.APPLICATION_JSON.with_schema(ERROR_SCHEMA)
    try:
        return zenoh.Encoding.APPLICATION_JSON.with_schema(topics.schema_name(typ))
    except ValueError:  # a type outside services/interfaces: still JSON, without a name
        return zenoh.Encoding.APPLICATION_JSON


def topic_encoding(topic: topics.Topic) -> zenoh.Encoding:
    """A registry topic's encoding: JSON with the sample type's name; binary (jpeg) with its header's name."""
    if topic.encoding == "json":
        return json_encoding(topic.type) if topic.type is not None else zenoh.Encoding.APPLICATION_JSON
    base = _BINARY.get(topic.encoding) or zenoh.Encoding(topic.encoding)
    return base.with_schema(topics.schema_name(topic.header)) if topic.header is not None else base


def send_reply(query: zenoh.Query, msg: msgspec.Struct) -> None:
    """Reply with an encoded message, its encoding naming the type (raises CodecError on an invalid one)."""
    query.reply(query.key_expr, encode(msg), encoding=json_encoding(type(msg)))


def send_error(query: zenoh.Query, err: ErrorReply) -> None:
    """An error reply, encoded as `application/json;cruciswab.common.ErrorReply`."""
    query.reply_err(msgspec.json.encode(err), encoding=json_encoding(ErrorReply))


def exact_only(key: str, callback: Callable[[zenoh.Query], None]) -> Callable[[zenoh.Query], None]:
    """A queryable callback that serves only queries on its exact key.

    A wildcard query (`get swab/**`, a tool discovering the bus) carries no request for any one service: answering
    it with a `malformed` error would be noise, and a command must never be read from one. It is dropped
    unanswered (its final reply goes out, so the querier does not wait), before it reaches the service's inbox.
    """
    def on_query(query: zenoh.Query) -> None:
        if str(query.key_expr) != key:
            query.drop()
            return
        callback(query)

    return on_query
