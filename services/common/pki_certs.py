"""X.509 building blocks of the PKI: an ECDSA P-256 CA, role certificates, and owner-only key files."""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, rsa
from cryptography.hazmat.primitives.asymmetric.types import PrivateKeyTypes
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

ORG = "cruciswab"
# Every cert names the loopback host both ways: zenoh checks the server name it dialled against the SANs.
DEFAULT_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1", "::1")
DEFAULT_DAYS = 825
CA_DAYS = 3650
# Backdated so a host whose clock is a little behind the issuing one still accepts the cert.
CLOCK_SKEW = dt.timedelta(hours=1)


class PkiError(RuntimeError):
    """A PKI that cannot be created, read or used; the message is one line naming the file."""


@dataclass(frozen=True)
class Identity:
    """A certificate and its private key (the CA's, or a role's)."""

    cert: x509.Certificate
    key: PrivateKeyTypes


def now_utc() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn), x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORG)])


def _ip(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        return None


def merge_hosts(*groups: Iterable[str]) -> tuple[str, ...]:
    """Host names and addresses in first-seen order, normalised (lower-case names, canonical IPs), no repeats."""
    seen: dict[str, None] = {}
    for group in groups:
        for h in (h.strip() for h in group):
            if h:
                ip = _ip(h)
                seen.setdefault(str(ip) if ip else h.lower(), None)
    return tuple(seen)


def hosts_of(cert: x509.Certificate) -> list[str]:
    """The cert's subjectAltNames as strings (DNS names and IP addresses); [] without the extension."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [str(n.value) for n in san if isinstance(n, x509.DNSName | x509.IPAddress)]


def _usage(cert_sign: bool) -> x509.KeyUsage:
    return x509.KeyUsage(digital_signature=not cert_sign, content_commitment=False, key_encipherment=False,
                         data_encipherment=False, key_agreement=False, key_cert_sign=cert_sign, crl_sign=cert_sign,
                         encipher_only=False, decipher_only=False)


def make_ca(cn: str = "cruciswab local CA", not_before: dt.datetime | None = None,
            not_after: dt.datetime | None = None) -> Identity:
    """A self-signed ECDSA P-256 CA (pathlen 0: it signs role certificates only)."""
    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or now_utc() - CLOCK_SKEW
    end = not_after or start + dt.timedelta(days=CA_DAYS)
    cert = (
        x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn)).public_key(key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(cert_sign=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Identity(cert, key)


def issue_cert(ca: Identity, role: str, not_before: dt.datetime | None = None, not_after: dt.datetime | None = None,
               hosts: Iterable[str] = ()) -> Identity:
    """A role's identity signed by `ca`: CN=role, serverAuth+clientAuth, SANs = loopback + `hosts`."""
    if not isinstance(ca.key, ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey):
        raise PkiError("the CA key must be an EC or RSA key")
    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or now_utc() - CLOCK_SKEW
    end = not_after or min(start + dt.timedelta(days=DEFAULT_DAYS), ca.cert.not_valid_after_utc)
    sans: list[x509.GeneralName] = []
    for h in merge_hosts(DEFAULT_HOSTS, hosts):
        ip = _ip(h)
        sans.append(x509.IPAddress(ip) if ip else x509.DNSName(h))
    try:
        aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(
            ca.cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value)
    except x509.ExtensionNotFound:
        aki = x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key())
    cert = (
        x509.CertificateBuilder().subject_name(_name(role)).issuer_name(ca.cert.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_usage(cert_sign=False), critical=True)
        # Both: every service is a client of the router, and a router is a client of another host's router.
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(aki, critical=False)
        .sign(ca.key, hashes.SHA256())
    )
    return Identity(cert, key)


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write a temp file created with `mode` (so a key is never readable by others, not even briefly), then
    rename it over `path`: a reader sees the old file or the new one, never half of one."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_identity(directory: str | Path, name: str, ident: Identity) -> list[Path]:
    """`<name>.pem` (0644) and `<name>.key` (PKCS8, unencrypted, 0600) in `directory`, replacing old ones."""
    d = Path(directory)
    key_pem = ident.key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                      serialization.NoEncryption())
    _write(d / f"{name}.key", key_pem, 0o600)
    _write(d / f"{name}.pem", ident.cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return [d / f"{name}.pem", d / f"{name}.key"]


def load_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise PkiError(f"{path}: missing") from None
    except OSError as exc:
        raise PkiError(f"{path}: unreadable ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise PkiError(f"{path}: not a PEM certificate ({exc})") from None


def load_key(path: Path) -> PrivateKeyTypes:
    try:
        return serialization.load_pem_private_key(path.read_bytes(), password=None)
    except FileNotFoundError:
        raise PkiError(f"{path}: missing") from None
    except OSError as exc:
        raise PkiError(f"{path}: unreadable ({exc.strerror or exc})") from None
    except (ValueError, TypeError) as exc:
        raise PkiError(f"{path}: not an unencrypted PEM private key ({exc})") from None


def same_key(key: PrivateKeyTypes, cert: x509.Certificate) -> bool:
    """Whether `key` is the private half of `cert`'s public key."""
    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return bool(key.public_key().public_bytes(*fmt) == cert.public_key().public_bytes(*fmt))
