"""The router's read-only admin space (configs/zenoh/router.json5): its sessions, and who holds which token."""

from __future__ import annotations

import json
from typing import Any

import zenoh

ROUTER = "@/*/router"


def queryables_key(prefix: str) -> str:
    return f"{ROUTER}/queryable/{prefix}/**"


def tokens_key(prefix: str) -> str:
    return f"{ROUTER}/token/{prefix}/alive/*"


def ask(session: zenoh.Session, key: str, timeout_s: float) -> Any:
    """Start a get on the admin space; iterate the result later (it fills while other work goes on)."""
    return session.get(key, timeout=timeout_s)


def _docs(replies: Any) -> list[tuple[str, Any]]:
    out = []
    for r in replies:
        if r.ok is None:
            continue
        try:
            out.append((str(r.ok.key_expr), json.loads(r.ok.payload.to_bytes())))
        except ValueError:  # a binary entry (the metrics are gzip): not ours
            continue
    return out


def sessions(replies: Any) -> list[dict[str, Any]] | None:
    """The router's sessions (zid, whatami, links) from `@/<zid>/router`; None when no router answered."""
    out: list[dict[str, Any]] | None = None
    for _, doc in _docs(replies):
        out = out or []
        for se in doc.get("sessions", []):
            out.append({"zid": str(se.get("peer", "")), "whatami": str(se.get("whatami", "?")),
                        "links": [str(ln.get("dst", "")) for ln in se.get("links", [])]})
    return out


def token_names(replies: Any) -> dict[str, str]:
    """Session id -> the name of its liveliness token (`alive/<name>`), from `@/<zid>/router/token/...`."""
    out: dict[str, str] = {}
    for key, doc in _docs(replies):
        name = key.rsplit("/", 1)[-1]
        for zid in list(doc.get("clients", [])) + list(doc.get("peers", [])):
            out[str(zid)] = name
    return out


def served(replies: Any) -> set[str]:
    """The keys someone serves a queryable on, from `@/<zid>/router/queryable/<key>`."""
    return {key.split("/queryable/", 1)[1] for key, _ in _docs(replies) if "/queryable/" in key}
