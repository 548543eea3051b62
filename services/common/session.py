"""Zenoh sessions from config files: endpoint, lease and scouting checks, and the role's mutual-TLS identity."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import msgspec
import zenoh

from . import tls

log = logging.getLogger(__name__)

MAX_LEASE_MS = 1000

# Zenoh's runtime threads (ZENOH_RUNTIME, read once, when a process opens its first session). Its default is
# five runtimes of their own (app, acc, tx, rx with two workers, net), and a link accepted on `acc` is
# polled by acc's thread, which then wakes rx's: a hop per sample. Here acceptance, timers and the API's
# futures run on the receive runtime (its two workers: one blocked, e.g. on the GIL in a callback, leaves the
# other routing), and the transmit runtime stays apart (a receive blocked on a full transmit queue must never
# wait for its own thread). Measured in the stack (docs/performance.md): the router 9.8 -> 7.2 % of a core
# running, 4.2 -> 3.2 % idle; 3 threads fewer per process. An operator's own ZENOH_RUNTIME is kept.
RUNTIME_ENV = "ZENOH_RUNTIME"
RUNTIME = "(acc: (handover: rx), net: (handover: rx), app: (handover: rx))"


def use_runtime() -> None:
    """This process's Zenoh runtime threads: RUNTIME, unless ZENOH_RUNTIME says otherwise (before any session)."""
    os.environ.setdefault(RUNTIME_ENV, RUNTIME)


class BusConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The `[bus]` table of every service config."""

    prefix: str = "swab"
    zenoh: str = "configs/zenoh/client.json5"
    # Overrides of the file's endpoints (tests pass a free port per test; `swab up` passes its router's).
    connect: list[str] = msgspec.field(default_factory=list)
    listen: list[str] = msgspec.field(default_factory=list)
    # The deployment's certificates (docs/security.md): ca.pem and <role>.pem/.key; relative to the project.
    pki: str = ".swab/pki"
    # The certificate this session presents; empty: the service's own name (the router's ACL keys on it).
    identity: str = ""
    # Plain TCP without authentication or access control: development only, logged loudly (or SWAB_INSECURE=1).
    insecure: bool = False


class BusError(RuntimeError):
    pass


def _endpoints(cfg: zenoh.Config, key: str) -> list[str]:
    try:
        v = json.loads(cfg.get_json(key))
    except Exception:  # an absent key reads as an error in zenoh-python
        return []
    return [str(e) for e in v] if isinstance(v, list) else []


def zenoh_config(path: str | Path, connect: list[str] | None = None, listen: list[str] | None = None, *,
                 role: str | None = None, pki: str | Path = ".swab/pki", insecure: bool = False) -> zenoh.Config:
    """Load a JSON5 Zenoh config, apply endpoint overrides, and enforce the project's safety and security settings.

    Secure (the default): every endpoint is tls/ and the session presents `role`'s certificate (mutual TLS).
    Insecure (`insecure=True` or SWAB_INSECURE=1): the file's tls/ endpoints become tcp/, loudly logged.
    """
    use_runtime()  # every session and the embedded router come through here, before zenoh.open
    p = Path(path)
    if not p.is_file():
        raise BusError(f"zenoh config {p} does not exist")
    try:
        cfg = zenoh.Config.from_file(str(p))
    except Exception as exc:  # zenoh raises its own ZError with the parser's text
        raise BusError(f"zenoh config {p} is invalid: {exc}") from exc
    plain = tls.insecure_requested(insecure)
    for key, override in (("connect/endpoints", connect), ("listen/endpoints", listen)):
        eps = list(override) if override else _endpoints(cfg, key)
        if plain and not override:
            eps = [("tcp/" + e[4:]) if e.startswith("tls/") else e for e in eps]
        try:
            tls.check_endpoints(eps, plain, key.split("/")[0])
        except tls.SecurityError as exc:
            raise BusError(str(exc)) from exc
        if eps:
            cfg.insert_json5(key, json.dumps(eps))
    lease = json.loads(cfg.get_json("transport/link/tx/lease"))
    if not isinstance(lease, int) or lease > MAX_LEASE_MS:
        raise BusError(f"zenoh config {p}: transport/link/tx/lease is {lease} ms, must be <= {MAX_LEASE_MS} ms")
    if json.loads(cfg.get_json("scouting/multicast/enabled")):
        raise BusError(f"zenoh config {p}: scouting/multicast/enabled must be false (explicit endpoints only)")
    if plain:
        log.warning("%s (session %s)", tls.INSECURE_WARNING, role or "?")
        return cfg
    if not role:
        raise BusError("a secure zenoh session needs an identity (a role of services/common/pki.py ROLES); "
                       "pass --insecure for a development session in plain TCP")
    try:
        tls.validate_identity(pki, role)
    except tls.SecurityError as exc:
        raise BusError(str(exc)) from exc
    tls.apply(cfg, pki, role, listen=bool(_endpoints(cfg, "listen/endpoints")))
    return cfg


def open_session(bus: BusConfig, role: str | None = None, wait: bool = False,
                 settings: dict[str, str] | None = None) -> zenoh.Session:
    """A session as `role` (else bus.identity); a secure one that cannot connect says why (the TLS verdict).

    `wait`: retry as the zenoh file's connect/timeout_ms says (a service waits for its router); otherwise one
    attempt, so a command says at once that no stack answers. `settings`: Zenoh config key -> JSON5 value
    inserted over the file's (e.g. the monitor's `downsampling`).
    """
    who = bus.identity or role
    cfg = zenoh_config(bus.zenoh, bus.connect or None, bus.listen or None, role=who, pki=bus.pki,
                       insecure=bus.insecure)
    for key, value in (settings or {}).items():
        cfg.insert_json5(key, value)
    if not wait:
        cfg.insert_json5("connect/timeout_ms", "0")
    else:  # a service started before its router says what it waits for (compose's logs)
        log.info("%s: connecting to %s (retried as %s says)", who or "insecure session",
                 ", ".join(bus.connect or _endpoints(cfg, "connect/endpoints")), bus.zenoh)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        eps = bus.connect or _endpoints(cfg, "connect/endpoints")
        why = ""
        if who and not tls.insecure_requested(bus.insecure) and eps:
            why = f"; {tls.diagnose(eps[0], bus.pki, who)}"
        raise BusError(f"cannot open zenoh session as {who or 'insecure'} ({bus.zenoh}, connect={eps}): "
                       f"{_first_line(exc)}{why}") from exc


def _first_line(exc: Exception) -> str:
    # zenoh's errors end in a Rust source path ("at /root/.cargo/...rs:388"): not for operators.
    return str(exc).split(" at /", 1)[0].strip()
