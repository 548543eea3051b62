"""The explicit backend registries: a config's `type` tag picks the factory, an unknown one is named."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeVar

F = TypeVar("F")


class UnknownType(ValueError):
    """A config names a backend type that its registry does not have."""


def type_tag(cfg: object) -> str:
    """The `type` string of a tagged msgspec config Struct (`[backend].type = "serial"` -> "serial")."""
    return str(type(cfg).__struct_config__.tag)  # type: ignore[attr-defined]


def pick(registry: Mapping[str, F], cfg: object, what: str, error: type[Exception] = UnknownType) -> F:
    """The factory registered for `cfg`'s type; `error` (naming the known types) for an unknown one."""
    kind = type_tag(cfg)
    try:
        return registry[kind]
    except KeyError:
        raise error(f"unknown {what} type {kind!r}; known: {sorted(registry)}") from None
