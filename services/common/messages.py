"""Base message types and the JSON codec every bus boundary goes through."""

from __future__ import annotations

import math
from typing import Annotated, Any, TypeVar

import msgspec

# Bounded scalar types. Every number on the bus carries bounds, so NaN, inf and absurd values are
# rejected by the decoder with the field's path in the message.
StampNs = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
Seq = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
RequestId = Annotated[str, msgspec.Meta(min_length=1, max_length=128)]
ShortText = Annotated[str, msgspec.Meta(max_length=1024)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]

Mm = Annotated[float, msgspec.Meta(ge=-10_000.0, le=10_000.0)]
PositiveMm = Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)]
Rad = Annotated[float, msgspec.Meta(ge=-2 * math.pi, le=2 * math.pi)]
Seconds = Annotated[float, msgspec.Meta(ge=0.0, le=86_400.0)]
Unit = Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)]
Fraction = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Hz = Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)]
SpeedMmS = Annotated[float, msgspec.Meta(gt=0.0, le=1_000.0)]
AccelMmS2 = Annotated[float, msgspec.Meta(gt=0.0, le=100_000.0)]
SpeedRadS = Annotated[float, msgspec.Meta(gt=0.0, le=100.0)]
AccelRadS2 = Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)]
ForceN = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]
PressureKpa = Annotated[float, msgspec.Meta(ge=-200.0, le=1_000.0)]

Vec3Mm = Annotated[list[Mm], msgspec.Meta(min_length=3, max_length=3)]
UnitVec3 = Annotated[list[Unit], msgspec.Meta(min_length=3, max_length=3)]
# A homogeneous transform, row-major 4x4, translation in mm.
Pose = Annotated[list[Mm], msgspec.Meta(min_length=16, max_length=16)]


class Message(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Every message on the bus: a source stamp from the service clock and a per-publisher sequence."""

    stamp_ns: StampNs
    seq: Seq


class Request(Message, kw_only=True):
    """A query body: carries the id that the reply echoes."""

    id: RequestId


class Reply(Message, kw_only=True):
    id: RequestId


class ErrorBody(msgspec.Struct, forbid_unknown_fields=True):
    code: Name
    message: ShortText


class ErrorReply(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A failed request: `{"id": ..., "error": {"code": ..., "message": ...}}` plus stamp and seq."""

    id: str | None
    error: ErrorBody
    stamp_ns: StampNs = 0
    seq: Seq = 0


class CodecError(ValueError):
    """A payload that does not decode into its message type; the text names the field."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


T = TypeVar("T")

_encoder = msgspec.json.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    """Encode a message, refusing values its own type would reject (NaN, inf, out of range).

    msgspec encodes NaN as `null` and does not check bounds on construction, so an outgoing message
    is round-tripped through its decoder: a bad value fails here, in the sender, not in every receiver.
    """
    data = _encoder.encode(msg)
    try:
        msgspec.json.decode(data, type=type(msg))
    except msgspec.ValidationError as exc:
        raise CodecError("invalid_outgoing", f"{type(msg).__name__}: {exc}") from exc
    return data


def decode(data: bytes | bytearray | memoryview, typ: type[T]) -> T:
    """Decode a payload into `typ`; malformed JSON, unknown fields, wrong types and bounds raise CodecError."""
    try:
        return msgspec.json.decode(bytes(data), type=typ)
    except msgspec.ValidationError as exc:
        raise CodecError("invalid_message", f"{_name(typ)}: {exc}") from exc
    except msgspec.DecodeError as exc:
        raise CodecError("malformed", f"{_name(typ)}: {exc}") from exc


class _IdOnly(msgspec.Struct):
    id: Any = None


def peek_id(data: bytes | bytearray | memoryview) -> str | None:
    """Best-effort request id from a payload that failed to decode, so even its error reply can echo it."""
    try:
        rid = msgspec.json.decode(bytes(data), type=_IdOnly).id
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    if isinstance(rid, str) and 0 < len(rid) <= 128:
        return rid
    return None


def json_schema(typ: type) -> dict[str, Any]:
    """The JSON Schema of a message type (used by docs and the recorder)."""
    return msgspec.json.schema(typ)


def _name(typ: object) -> str:
    return getattr(typ, "__name__", repr(typ))


class Sequencer:
    """Per-publisher sequence numbers; one instance per published stream."""

    def __init__(self) -> None:
        self._n = 0

    def next(self) -> int:
        n = self._n
        self._n += 1
        return n
