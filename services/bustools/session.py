"""The bus tools' operator session and key resolution against the topic registry, with one-line errors."""

from __future__ import annotations

import difflib
import json
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from services.common import tls
from services.common.bus import BusConfig, BusError, open_session
from services.common.keys import Keys
from services.interfaces import topics

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
ROLE = "operator"  # the console's certificate (services/common/pki.py ROLES)
# Exit codes, as every `swab` command's: 1 failed or refused, 2 usage, 3 no stack answers.
FAILED, USAGE, NO_STACK = 1, 2, 3


class ToolError(Exception):
    """What the operator can act on: one line and the exit code."""

    def __init__(self, message: str, code: int = FAILED) -> None:
        super().__init__(" ".join(message.split()))
        self.code = code


@dataclass
class Opts:
    """What every bus tool takes: --prefix, --connect, --config, --pki, --insecure."""

    prefix: str = "swab"
    connect: list[str] = field(default_factory=list)
    configs: Path = ROOT / "configs"
    pki: Path = ROOT / ".swab/pki"
    insecure: bool = False

    @property
    def secure(self) -> bool:
        return not tls.insecure_requested(self.insecure)

    @property
    def zenoh_file(self) -> Path:
        return self.configs / "zenoh" / "client.json5"

    def keys(self) -> Keys:
        try:
            return Keys(self.prefix)
        except ValueError as exc:
            raise ToolError(f"{exc} (--prefix)", USAGE) from None

    def endpoint(self) -> str:
        if self.connect:
            return ", ".join(self.connect)
        try:
            eps = json.loads(zenoh.Config.from_file(str(self.zenoh_file)).get_json("connect/endpoints"))
        except Exception:  # an unreadable file is reported by the session itself
            return str(self.zenoh_file)
        return ", ".join(tls.endpoint_for(str(e), self.insecure) for e in eps) or str(self.zenoh_file)


@contextmanager
def operator_session(opts: Opts) -> Iterator[zenoh.Session]:
    """The operator's session, closed on exit; ToolError when it cannot be had."""
    opts.keys()
    if not opts.zenoh_file.is_file():
        raise ToolError(f"no zenoh client config at {opts.zenoh_file} — pass --config DIR with zenoh/client.json5",
                        USAGE)
    bus = BusConfig(prefix=opts.prefix, zenoh=str(opts.zenoh_file), connect=list(opts.connect), pki=str(opts.pki),
                    insecure=opts.insecure)
    try:
        session = open_session(bus, ROLE)
    except BusError as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else "cannot open zenoh session"
        if "Unable to connect" in text or ("cannot open zenoh session" in text and "TLS" not in text):
            raise ToolError(f"no stack answers on {opts.endpoint()} — start it with 'swab up'", NO_STACK) from None
        raise ToolError(f"{text} — check --config/--pki, or `swab certs check`", USAGE) from None
    try:
        yield session
    finally:
        session.close()


@dataclass(frozen=True)
class Target:
    """A key as given on the command line, made absolute, with its registry topic (None: a wildcard)."""

    key: str
    suffix: str
    topic: topics.Topic | None

    @property
    def wildcard(self) -> bool:
        return "*" in self.key


def resolve(key: str, prefix: str) -> Target:
    """`motors/state` or `swab/motors/state` -> the absolute key and its topic; an unknown key says what is near."""
    k = key.strip().strip("/")
    if not k:
        raise ToolError("empty key — give one of `swab topics`' keys, e.g. motors/state", USAGE)
    absolute = k if k.startswith(prefix + "/") else f"{prefix}/{k}"
    suffix = absolute[len(prefix) + 1:]
    try:
        zenoh.KeyExpr(absolute)
    except Exception as exc:  # zenoh's own reason (e.g. `**` not alone in its chunk)
        why = str(exc).splitlines()[0].split(" at /", 1)[0]
        raise ToolError(f"invalid key expression {absolute!r}: {why}", USAGE) from None
    if suffix in topics.BY_SUFFIX:  # a registry key, `alive/*` included
        return Target(absolute, suffix, topics.BY_SUFFIX[suffix])
    if "*" in suffix:
        if not any(zenoh.KeyExpr(absolute).intersects(zenoh.KeyExpr(t.key(prefix).replace("*", "x")))
                   for t in topics.TOPICS):
            raise ToolError(f"{absolute!r} matches no key of the topic registry (`swab topics` lists them)", USAGE)
        return Target(absolute, suffix, None)
    topic = topics.lookup(suffix)
    if topic is None:
        near = difflib.get_close_matches(suffix, [t.suffix for t in topics.TOPICS], n=1)
        hint = f" — did you mean {near[0]!r}?" if near else ""
        raise ToolError(f"unknown key {suffix!r}{hint} (`swab topics` lists every key)", USAGE)
    return Target(absolute, suffix, topic)


def topic_of(key: str, prefix: str) -> topics.Topic | None:
    """The registry topic of a received key (None: not a registered key)."""
    return topics.lookup(key.removeprefix(prefix + "/")) if key.startswith(prefix + "/") else None
