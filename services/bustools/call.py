"""`swab call`: a request built from the registry's type (id, stamp_ns, seq filled in), validated, sent, answered."""

from __future__ import annotations

import json
import time
import types
import typing
import uuid
from dataclasses import dataclass
from typing import Any

import msgspec
import zenoh

from services.common.encoding import json_encoding
from services.common.messages import CodecError, ErrorReply, decode, encode
from services.interfaces import topics

from . import admin
from .session import USAGE, ToolError
from .show import short

# Filled in when the request leaves them out: a call is one request, stamped now, the first of its stream.
AUTO_FIELDS = ("id", "stamp_ns", "seq")


def field_names(typ: Any) -> set[str]:
    """Every field of a struct type, or of any member of a union of them."""
    members = typing.get_args(typ) if typing.get_origin(typ) in (typing.Union, types.UnionType) else (typ,)
    out: set[str] = set()
    for m in members:
        if isinstance(m, type) and issubclass(m, msgspec.Struct):
            out.update(f.encode_name for f in msgspec.structs.fields(m))
    return out


def build_request(topic: topics.Topic, text: str | None) -> bytes | None:
    """The request's bytes, validated as the server will; ToolError (one line naming the field) if invalid."""
    name = short(topic.type_name) if topic.type is not None else topic.suffix
    if topic.type is None:
        if text is not None and text.strip() not in ("", "{}"):
            raise ToolError(f"{topic.suffix} takes no request body (only selector parameters: --params)", USAGE)
        return None
    try:
        body = json.loads(text) if text is not None and text.strip() else {}
    except json.JSONDecodeError as exc:
        raise ToolError(f"the request is not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}", USAGE) from None
    if not isinstance(body, dict):
        raise ToolError(f"the request must be a JSON object (a {name})", USAGE)
    fields = field_names(topic.type)
    auto = {"id": f"call-{uuid.uuid4().hex[:12]}", "stamp_ns": time.time_ns(), "seq": 0}
    for f in AUTO_FIELDS:
        if f in fields:
            body.setdefault(f, auto[f])
    data = json.dumps(body).encode()
    try:
        msg = msgspec.json.decode(data, type=topic.type)  # as the server decodes it, with the same bounds
        return encode(msg)
    except msgspec.ValidationError as exc:
        raise ToolError(f"invalid {name}: {exc}", USAGE) from None
    except CodecError as exc:
        raise ToolError(f"invalid {name}: {exc}", USAGE) from None


@dataclass(frozen=True)
class Answer:
    """One reply: ok or an error reply, as received (text) and whether it decodes as its type."""

    ok: bool
    text: str
    replier: str
    note: str = ""  # why it does not decode as the registry's reply type (or ErrorReply)
    code: str = ""  # an error reply's code
    message: str = ""


def call(session: zenoh.Session, key: str, prefix: str, topic: topics.Topic, payload: bytes | None, params: str,
         timeout_s: float) -> list[Answer]:
    """Send the query and collect every reply (several servers answer safety/clear) until the timeout."""
    selector = f"{key}?{params}" if params else key
    kw: dict[str, Any] = {}
    if payload is not None:
        kw.update(payload=payload, encoding=json_encoding(topic.type))
    # Who is who: the router's admin space maps each liveliness token to its session (asked alongside).
    tokens = admin.ask(session, admin.tokens_key(prefix), min(timeout_s, 1.0))
    out = []
    replies = list(session.get(selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE, **kw))
    names = admin.token_names(tokens)
    for rep in replies:
        zid = str(rep.replier_id.zid) if rep.replier_id is not None else ""
        replier = names.get(zid, zid[:8] or "?")
        if rep.ok is not None:
            data = rep.ok.payload.to_bytes()
            note = ""
            if topic.reply is not None:
                try:
                    decode(data, topic.reply)
                except CodecError as exc:
                    note = f"does not decode as {topics.schema_name(topic.reply)}: {exc}"
            out.append(Answer(True, data.decode(errors="replace"), replier, note))
            continue
        assert rep.err is not None
        data = rep.err.payload.to_bytes()
        try:
            e = decode(data, ErrorReply)
            out.append(Answer(False, data.decode(errors="replace"), replier, code=e.error.code,
                              message=e.error.message))
        except CodecError as exc:
            text = data.decode(errors="replace")
            out.append(Answer(False, text, replier, note=f"not an ErrorReply: {exc}", code="error", message=text))
    return out

