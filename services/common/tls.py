"""Mutual TLS on every Zenoh link: the role's certificate into a session config, and why a handshake failed."""

from __future__ import annotations

import json
import logging
import os
import socket
import ssl
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
INSECURE_ENV = "SWAB_INSECURE"
INSECURE_WARNING = ("INSECURE: plain TCP, no authentication, no access control -- any process that reaches the "
                    "router can command the robot. Development only (docs/security.md)")


class SecurityError(RuntimeError):
    pass


def insecure_requested(flag: bool) -> bool:
    """`--insecure` / `[bus] insecure = true`, or SWAB_INSECURE=1 (the test harness): the only ways to plain TCP."""
    return flag or os.environ.get(INSECURE_ENV, "") == "1"


def pki_path(pki: str | Path) -> Path:
    p = Path(pki)
    return p if p.is_absolute() else ROOT / p


def role_files(pki: str | Path, role: str) -> tuple[Path, Path, Path]:
    """(ca.pem, <role>.pem, <role>.key) of a PKI directory (docs/security.md "Certificates")."""
    d = pki_path(pki)
    return d / "ca.pem", d / f"{role}.pem", d / f"{role}.key"


def endpoint_for(endpoint: str, insecure: bool) -> str:
    """A configured endpoint in the session's scheme: tls/ stays, or becomes tcp/ for an insecure session."""
    if insecure_requested(insecure) and endpoint.startswith("tls/"):
        return "tcp/" + endpoint[4:]
    return endpoint


def check_endpoints(endpoints: list[str], insecure: bool, what: str) -> None:
    """Secure sessions use only tls/ endpoints; plain tcp/ needs the explicit insecure switch."""
    for ep in endpoints:
        scheme = ep.split("/", 1)[0]
        if insecure and scheme != "tcp":
            raise SecurityError(f"{what} endpoint {ep!r}: --insecure sessions use tcp/ endpoints")
        if not insecure and scheme != "tls":
            raise SecurityError(f"{what} endpoint {ep!r} is not TLS: use tls/HOST:PORT (the default), or pass "
                                "--insecure for a development session in plain TCP")


def validate_identity(pki: str | Path, role: str) -> None:
    """Fail before connecting, with the file and the problem named, if this role's identity is unusable."""
    from . import pki as pkilib

    d = pki_path(pki)
    if not (d / "ca.pem").is_file():
        raise SecurityError(f"no PKI at {d} (ca.pem missing): run `swab certs init {d}` or point [bus].pki at "
                            "the deployment's certificates (docs/security.md)")
    problems = pkilib.errors(pkilib.check(d, (role,)))
    if problems:
        raise SecurityError(f"identity {role!r} in {d}: " + "; ".join(problems))


def tls_settings(pki: str | Path, role: str, listen: bool) -> dict[str, Any]:
    """The `transport/link/tls` table: trust only the deployment's CA, present this role's certificate."""
    ca, cert, key = role_files(pki, role)
    t: dict[str, Any] = {
        "root_ca_certificate": str(ca),
        "enable_mtls": True,
        "connect_private_key": str(key),
        "connect_certificate": str(cert),
        # The router's certificate must name the host it is reached at (SANs), as a browser checks.
        "verify_name_on_connect": True,
        # A certificate that expires while connected closes its link, rather than living on until restart.
        "close_link_on_expiration": True,
    }
    if listen:
        t.update(listen_private_key=str(key), listen_certificate=str(cert))
    return t


def apply(cfg: Any, pki: str | Path, role: str, listen: bool) -> None:
    """Put this role's TLS settings into a zenoh.Config."""
    cfg.insert_json5("transport/link/tls", json.dumps(tls_settings(pki, role, listen)))


def diagnose(endpoint: str, pki: str | Path, role: str, timeout_s: float = 3.0) -> str:
    """Why a TLS session to `endpoint` fails: one handshake with Python's ssl, the peer's alert in words.

    Zenoh only says "Unable to connect ... Timeout"; the router logs the reason, the client would not know it.
    Under TLS 1.3 the server checks the client certificate after the client's handshake is done, so its
    verdict (an alert) arrives on the first read.
    """
    scheme, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    host = host.strip("[]")
    if scheme != "tls" or not port.isdigit():
        return f"{endpoint} is not a tls/HOST:PORT endpoint"
    ca, cert, key = role_files(pki, role)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    try:
        ctx.load_verify_locations(cafile=str(ca))
        ctx.load_cert_chain(str(cert), str(key))
    except (OSError, ssl.SSLError) as exc:
        return f"cannot load {role}'s certificate or the CA from {pki_path(pki)}: {exc}"
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s) as raw, \
                ctx.wrap_socket(raw, server_hostname=host) as s:
            s.settimeout(timeout_s)
            try:
                s.recv(1)
            except TimeoutError:
                return "TLS handshake succeeds: the router accepts this certificate (look at the router's log)"
    except ssl.SSLCertVerificationError as exc:
        return (f"this client does not trust the router's certificate ({exc.verify_message}): ca.pem must be "
                "the deployment's CA and the router's certificate must name the host (SANs)")
    except ssl.SSLError as exc:
        return _alert_text(exc)
    except TimeoutError:
        return f"no answer from {host}:{port} within {timeout_s:.0f} s"
    except OSError as exc:
        return f"cannot reach {host}:{port}: {exc.strerror or exc} (is the router up? `swab up`)"
    return "TLS handshake succeeds: the router accepts this certificate (look at the router's log)"


_ALERTS = {
    "unknown ca": "the router does not trust this certificate's issuer (a certificate from another CA)",
    # An issuer of the same name but another key (every deployment's local CA is "cruciswab local CA"): the
    # router finds the issuer by name, then the signature fails (rustls: BadSignature; the alert: decrypt_error).
    "decrypt error": "the router rejected this certificate: its signature does not verify with the router's CA "
                     "(a certificate from another CA of the same name, e.g. another deployment's local CA)",
    "certificate expired": "the router rejected this certificate as expired",
    "certificate required": "the router requires a client certificate (mutual TLS)",
    "bad certificate": "the router rejected this certificate (bad certificate)",
    "certificate revoked": "the router rejected this certificate as revoked",
    "wrong version number": "the router does not speak TLS on this port (a plain tcp/ listener?)",
}


def _alert_text(exc: ssl.SSLError) -> str:
    text = str(exc).lower()
    for needle, why in _ALERTS.items():
        if needle in text:
            return why
    return f"TLS handshake failed: {exc}"
