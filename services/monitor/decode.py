"""Decoding bus payloads for the monitor: the sender's own type when it exists, else plain JSON."""

from __future__ import annotations

import base64
import importlib
import logging
from functools import cache
from typing import Any

import msgspec
import numpy as np

from services.common.messages import CodecError, decode

log = logging.getLogger(__name__)


@cache
def resolve_type(module: str, names: tuple[str, ...]) -> type | None:
    """The first of `names` defined in `module`, or None when the module or the types do not exist (yet)."""
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        log.debug("monitor: %s not importable (%s): its keys are decoded as plain JSON", module, exc)
        return None
    for n in names:
        typ = getattr(mod, n, None)
        if isinstance(typ, type):
            return typ
    log.debug("monitor: none of %s in %s: decoded as plain JSON", names, module)
    return None


def decode_any(payload: bytes, module: str, names: tuple[str, ...]) -> Any:
    """Typed decode when the type exists (validation errors raise CodecError); otherwise a JSON dict."""
    typ = resolve_type(module, names)
    if typ is not None:
        return decode(payload, typ)
    try:
        return msgspec.json.decode(payload)
    except msgspec.DecodeError as exc:
        raise CodecError("malformed", f"{module}.{names[0]}: {exc}") from exc


def field(obj: Any, *names: str, default: Any = None) -> Any:
    """The first present field of a Struct or a dict."""
    for n in names:
        if isinstance(obj, dict):
            if n in obj:
                return obj[n]
        elif hasattr(obj, n):
            return getattr(obj, n)
    return default


def as_bytes(value: Any) -> bytes | None:
    """Bytes from a bytes field (a typed decode) or its base64 JSON text (a plain decode)."""
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value)
    if isinstance(value, str):
        try:
            return base64.b64decode(value, validate=True)
        except ValueError:
            return None
    return None


def pose4(flat: Any) -> np.ndarray:
    """A row-major 4x4 pose (16 numbers) as a matrix."""
    return np.asarray(flat, dtype=float).reshape(4, 4)


def is_pose(value: Any) -> bool:
    return isinstance(value, list | tuple) and len(value) == 16 and all(isinstance(v, int | float) for v in value)


def is_vec3(value: Any) -> bool:
    return isinstance(value, list | tuple) and len(value) == 3 and all(isinstance(v, int | float) for v in value)
