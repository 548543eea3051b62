"""`swab certs init|check|issue|show`: create, inspect and reissue the deployment's certificates."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cryptography.x509.oid import NameOID

from . import pki
from .pki_certs import load_cert


def _out(line: str = "", err: bool = False) -> None:
    (sys.stderr if err else sys.stdout).write(line + "\n")

HOSPITAL_CA = """\
To use a hospital CA instead of this local one, replace the files in {dir} (mode 700) with:
  ca.pem          the hospital CA's certificate (what every service trusts)
  <role>.pem      one certificate per role, common name = the role, extended key usage serverAuth and
  <role>.key      clientAuth, subjectAltNames = every host name / IP the router is reached at (and localhost,
                  127.0.0.1); the key unencrypted PEM, mode 600. Roles: {roles}
  no ca.key       the hospital keeps its CA key; a host only needs the roles it runs.
Then `swab certs check {dir}`.
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swab certs", description="The deployment's mutual-TLS certificates.")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="{init,check,issue,show}", help="what to do")
    dir_help = f"PKI directory (default {pki.DEFAULT_DIR})"
    i = sub.add_parser("init", help="create a local CA and one certificate per role")
    i.add_argument("dir", nargs="?", type=Path, default=pki.DEFAULT_DIR, help=dir_help)
    i.add_argument("--host", action="append", default=[], metavar="H",
                   help="an extra host name or IP in every certificate (repeatable)")
    i.add_argument("--days", type=int, default=pki.DEFAULT_DAYS, help="validity of the role certificates")
    i.add_argument("--force", action="store_true", help="replace an existing PKI")
    c = sub.add_parser("check", help="validate the PKI (exit 1 on a problem)")
    c.add_argument("dir", nargs="?", type=Path, default=pki.DEFAULT_DIR, help=dir_help)
    c.add_argument("--role", action="append", choices=pki.ROLES, help="check only these roles (repeatable)")
    s = sub.add_parser("issue", help="(re)issue one role's certificate from the local CA")
    s.add_argument("role", choices=pki.ROLES, help="the role whose certificate to (re)issue")
    s.add_argument("--dir", type=Path, default=pki.DEFAULT_DIR, help=dir_help)
    s.add_argument("--host", action="append", default=[], metavar="H", help="an extra host name or IP (repeatable)")
    s.add_argument("--days", type=int, default=pki.DEFAULT_DAYS, help="validity of the certificate")
    s.add_argument("--reset-hosts", action="store_true", help="drop the old certificate's extra hosts")
    w = sub.add_parser("show", help="role, common name, expiry and host names of every certificate")
    w.add_argument("dir", nargs="?", type=Path, default=pki.DEFAULT_DIR, help=dir_help)
    return p


def _init(a: argparse.Namespace) -> int:
    report = pki.init(a.dir, hosts=a.host, days=a.days, force=a.force)
    _out(f"wrote {len(report.written)} files in {report.dir}:")
    _out("  " + " ".join(p.name for p in report.written))
    _out(f"every certificate names: {', '.join(report.hosts)}")
    _out(f"keys are mode 600; {report.dir / 'ca.key'} signs new certificates (`swab certs issue ROLE`).\n")
    sys.stdout.write(HOSPITAL_CA.format(dir=report.dir, roles=", ".join(pki.ROLES)))
    return 0


def _check(a: argparse.Namespace) -> int:
    problems = pki.check(a.dir, a.role or pki.ROLES)
    for p in problems:
        _out(p)
    bad = pki.errors(problems)
    if bad:
        _out(f"{len(bad)} problem(s) in {a.dir}", err=True)
        return 1
    _out(f"{a.dir}: ok ({len(a.role or pki.ROLES)} roles)")
    return 0


def _issue(a: argparse.Namespace) -> int:
    written = pki.issue(a.dir, a.role, hosts=a.host, days=a.days, keep_hosts=not a.reset_hosts)
    cert = load_cert(written[0])
    _out(f"wrote {' '.join(str(p) for p in written)} (expires {cert.not_valid_after_utc:%Y-%m-%d}; "
          f"hosts {', '.join(pki.hosts_of(cert))})")
    return 0


def _show(a: argparse.Namespace) -> int:
    d: Path = a.dir
    if not d.is_dir():
        raise pki.PkiError(f"{d}: no such directory (`swab certs init` creates it)")
    _out(f"{'file':<16} {'common name':<22} {'expires':<11} hosts")
    for name in ("ca", *pki.ROLES):
        path = d / f"{name}.pem"
        if not path.exists():
            _out(f"{path.name:<16} missing")
            continue
        try:
            cert = load_cert(path)
        except pki.PkiError as exc:
            _out(f"{path.name:<16} {exc}")
            continue
        cn = ", ".join(str(x.value) for x in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME))
        _out(f"{path.name:<16} {cn:<22} {cert.not_valid_after_utc:%Y-%m-%d}  {', '.join(pki.hosts_of(cert))}")
    return 0


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    try:
        return {"init": _init, "check": _check, "issue": _issue, "show": _show}[a.cmd](a)
    except pki.PkiError as exc:
        _out(f"swab certs: {exc}", err=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
