"""The deployment's PKI: a local CA and one mutual-TLS identity (certificate + key) per role, and its checks."""

from __future__ import annotations

import datetime as dt
import fcntl
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from .pki_certs import (
    DEFAULT_DAYS,
    DEFAULT_HOSTS,
    Identity,
    PkiError,
    hosts_of,
    issue_cert,
    load_cert,
    load_key,
    make_ca,
    merge_hosts,
    now_utc,
    same_key,
    write_identity,
)

__all__ = ["DEFAULT_DAYS", "DEFAULT_DIR", "DEFAULT_HOSTS", "ROLES", "Identity", "PkiError", "Report", "RolePaths",
           "check", "ensure", "errors", "hosts_of", "init", "issue", "issue_cert", "load_ca", "make_ca",
           "role_paths", "write_identity"]

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DIR = ROOT / ".swab/pki"
# Certificate common names: one identity per role, so the router's access control can tell them apart.
ROLES: tuple[str, ...] = ("router", "kinematics", "motors", "vision", "platform", "task", "monitor", "recorder",
                          "sim", "operator")
EXPIRY_WARN_DAYS = 30
WARNING = "warning: "


class RolePaths(NamedTuple):
    """What zenoh's transport/link/tls needs for one role: root_ca_certificate, certificate, private key."""

    ca: Path
    cert: Path
    key: Path


@dataclass
class Report:
    """What init() wrote, and the host names every certificate carries."""

    dir: Path
    written: list[Path] = field(default_factory=list)
    hosts: tuple[str, ...] = ()


def role_paths(directory: str | Path, role: str) -> RolePaths:
    d = Path(directory)
    return RolePaths(d / "ca.pem", d / f"{role}.pem", d / f"{role}.key")


def _existing(d: Path) -> list[str]:
    names = ("ca.pem", "ca.key", *(f"{r}.{e}" for r in ROLES for e in ("pem", "key")))
    return [n for n in names if (d / n).exists()]


def _wide(path: Path) -> str | None:
    mode = path.stat().st_mode & 0o777
    return f"{path}: permissions {mode:o} are wider than 600" if mode & 0o077 else None


def init(directory: str | Path = DEFAULT_DIR, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS,
         force: bool = False) -> Report:
    """Create a local CA and every role's identity in `directory`; refuses to replace a PKI unless `force`."""
    d = Path(directory)
    if days < 1:
        raise PkiError(f"days must be at least 1, not {days}")
    found = _existing(d)
    if found and not force:
        listed = ", ".join(found[:3]) + (", ..." if len(found) > 3 else "")
        raise PkiError(f"{d} already holds a PKI ({listed}); use --force to replace it")
    try:
        d.mkdir(parents=True, exist_ok=True, mode=0o700)
        if d.stat().st_mode & 0o077:
            d.chmod(0o700)  # an existing directory: tightened before any key is written into it
        ca = make_ca()
        report = Report(d, write_identity(d, "ca", ca), merge_hosts(DEFAULT_HOSTS, hosts))
        end = min(now_utc() + dt.timedelta(days=days), ca.cert.not_valid_after_utc)
        for role in ROLES:
            report.written += write_identity(d, role, issue_cert(ca, role, not_after=end, hosts=hosts))
    except OSError as exc:
        raise PkiError(f"cannot write the PKI in {d}: {exc.strerror or exc}") from exc
    log.info("PKI created in %s for hosts %s", d, ", ".join(report.hosts))
    return report


def load_ca(directory: str | Path) -> Identity:
    """The local CA (ca.pem + ca.key); a hospital-issued PKI has no ca.key and cannot issue here."""
    d = Path(directory)
    if not (d / "ca.key").exists():
        raise PkiError(f"{d / 'ca.key'}: missing (certificates from an outside CA are reissued by that CA)")
    return Identity(load_cert(d / "ca.pem"), load_key(d / "ca.key"))


def issue(directory: str | Path, role: str, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS,
          keep_hosts: bool = True) -> list[Path]:
    """(Re)issue `role`'s identity from the local CA; its old cert's hosts are kept unless `keep_hosts` is False."""
    if role not in ROLES:
        raise PkiError(f"unknown role {role!r} (roles: {', '.join(ROLES)})")
    if days < 1:
        raise PkiError(f"days must be at least 1, not {days}")
    d = Path(directory)
    ca = load_ca(d)
    old = d / f"{role}.pem"
    kept = hosts_of(load_cert(old)) if keep_hosts and old.exists() else []
    end = min(now_utc() + dt.timedelta(days=days), ca.cert.not_valid_after_utc)
    try:
        written = write_identity(d, role, issue_cert(ca, role, not_after=end, hosts=[*kept, *hosts]))
    except OSError as exc:
        raise PkiError(f"cannot write {role}'s identity in {d}: {exc.strerror or exc}") from exc
    log.info("issued %s's certificate in %s", role, d)
    return written


def _validity(path: Path, cert: x509.Certificate, now: dt.datetime) -> list[str]:
    if cert.not_valid_before_utc > now:
        return [f"{path}: not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC"]
    if cert.not_valid_after_utc <= now:
        return [f"{path}: expired on {cert.not_valid_after_utc:%Y-%m-%d}"]
    left = cert.not_valid_after_utc - now
    if left < dt.timedelta(days=EXPIRY_WARN_DAYS):
        return [f"{WARNING}{path}: expires on {cert.not_valid_after_utc:%Y-%m-%d} (in {left.days} days)"]
    return []


def _check_role(d: Path, role: str, ca: x509.Certificate | None, now: dt.datetime) -> list[str]:
    _, cert_path, key_path = role_paths(d, role)
    try:
        cert = load_cert(cert_path)
        wide = _wide(key_path) if key_path.exists() else None
        if wide:
            return [wide]  # not read: a key others could read is compromised whatever it holds
        key = load_key(key_path)
    except PkiError as exc:
        return [str(exc)]
    problems: list[str] = []
    if not same_key(key, cert):
        problems.append(f"{key_path}: does not match the public key of {cert_path.name}")
    cns = [str(a.value) for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [role]:
        problems.append(f"{cert_path}: common name is {', '.join(cns) or 'missing'}, must be {role!r}")
    if ca is not None:
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature):
            problems.append(f"{cert_path}: not signed by {d / 'ca.pem'}")
    if not hosts_of(cert):
        problems.append(f"{cert_path}: no subjectAltName (zenoh checks the dialled host name against it)")
    try:
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        lacks = [n for o, n in ((ExtendedKeyUsageOID.SERVER_AUTH, "serverAuth"),
                                (ExtendedKeyUsageOID.CLIENT_AUTH, "clientAuth")) if o not in eku]
        if lacks:
            problems.append(f"{cert_path}: extended key usage lacks {' and '.join(lacks)}")
    except x509.ExtensionNotFound:
        pass  # no EKU extension: every usage is allowed
    return problems + _validity(cert_path, cert, now)


def check(directory: str | Path = DEFAULT_DIR, roles: Iterable[str] = ROLES) -> list[str]:
    """Every problem of the PKI for `roles`, one line each naming the file; warnings start with `warning: `.

    ca.key is optional (a hospital CA keeps its own key); when present it must be 0600 and match ca.pem.
    """
    d = Path(directory)
    now = now_utc()
    problems: list[str] = []
    ca: x509.Certificate | None = None
    try:
        ca = load_cert(d / "ca.pem")
        problems += _validity(d / "ca.pem", ca, now)
        try:
            is_ca = ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        except x509.ExtensionNotFound:
            is_ca = False
        if not is_ca:
            problems.append(f"{d / 'ca.pem'}: not a CA certificate (basicConstraints CA:TRUE)")
        ca_key = d / "ca.key"
        if ca_key.exists():
            wide = _wide(ca_key)
            if wide:
                problems.append(wide)
            elif not same_key(load_key(ca_key), ca):
                problems.append(f"{ca_key}: does not match the public key of ca.pem")
    except PkiError as exc:
        problems.append(str(exc))
    for role in roles:
        problems += _check_role(d, role, ca, now)
    return problems


def errors(problems: Iterable[str]) -> list[str]:
    """The problems that are not warnings."""
    return [p for p in problems if not p.startswith(WARNING)]


def ensure(directory: str | Path = DEFAULT_DIR, roles: Iterable[str] = ROLES) -> bool:
    """Create the PKI if the directory holds none (True); else validate it (False): warnings are logged, the
    first error raises PkiError (one line naming the file)."""
    d = Path(directory)
    if not _existing(d):  # only then the lock: an installed (maybe read-only) PKI is just checked
        try:
            d.mkdir(parents=True, exist_ok=True, mode=0o700)
            lock = os.open(d / ".lock", os.O_WRONLY | os.O_CREAT, 0o600)
        except OSError as exc:
            raise PkiError(f"cannot create the PKI in {d}: {exc.strerror or exc}") from exc
        try:
            # Two first starts at once must not both create a CA and mix their certificates.
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not _existing(d):
                init(d)
                return True
        finally:
            os.close(lock)
    problems = check(d, roles)
    for w in problems:
        if w.startswith(WARNING):
            log.warning("%s", w.removeprefix(WARNING))
    bad = errors(problems)
    if bad:
        more = f" (and {len(bad) - 1} more: `swab certs check {d}`)" if len(bad) > 1 else ""
        raise PkiError(bad[0] + more)
    return False


if __name__ == "__main__":
    import sys

    from .pki_cli import main

    sys.exit(main())
