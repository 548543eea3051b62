"""The deployment PKI: files and permissions, chain and names, every problem check() reports, the CLI, and
zenoh accepting the certificates for a mutual-TLS round trip."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import re
import shutil
import stat
import threading
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services import cli
from services.common import pki, pki_cli
from services.common.pki import ROLES, PkiError

from .conftest import free_port

NOW = dt.datetime.now(dt.UTC)


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def cert(d: Path, name: str) -> x509.Certificate:
    return x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())


@pytest.fixture
def pkidir(tmp_path: Path) -> Path:
    d = tmp_path / "pki"
    pki.init(d, hosts=["robot.local", "10.1.2.3"])
    return d


def test_init_writes_every_file_keys_owner_only_even_under_a_permissive_umask(tmp_path: Path) -> None:
    d = tmp_path / "pki"
    old = os.umask(0)  # the keys' mode comes from their creation, not from the caller's umask
    try:
        report = pki.init(d)
    finally:
        os.umask(old)
    names = {"ca.pem", "ca.key", *(f"{r}.pem" for r in ROLES), *(f"{r}.key" for r in ROLES)}
    assert {p.name for p in d.iterdir()} == names  # no temp files left behind
    assert {p.name for p in report.written} == names
    assert mode(d) == 0o700
    for p in d.iterdir():
        assert mode(p) == (0o600 if p.suffix == ".key" else 0o644), p


def test_init_tightens_an_existing_open_directory(tmp_path: Path) -> None:
    d = tmp_path / "pki"
    d.mkdir(mode=0o755)
    d.chmod(0o755)
    pki.init(d)
    assert mode(d) == 0o700


def test_every_role_has_its_cn_and_is_signed_by_the_ca_for_client_and_server_use(pkidir: Path) -> None:
    ca = cert(pkidir, "ca")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert ca.extensions.get_extension_for_class(x509.KeyUsage).value.key_cert_sign
    ca_ski = ca.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value.digest
    for role in ROLES:
        c = cert(pkidir, role)
        assert [a.value for a in c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == [role]
        assert [a.value for a in c.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)] == ["cruciswab"]
        c.verify_directly_issued_by(ca)
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        aki = c.extensions.get_extension_for_class(x509.AuthorityKeyIdentifier).value
        assert aki.key_identifier == ca_ski
        assert c.not_valid_after_utc - NOW > dt.timedelta(days=800)


def test_every_cert_names_loopback_and_the_extra_hosts_by_type(pkidir: Path) -> None:
    for role in ROLES:
        san = cert(pkidir, role).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == ["localhost", "robot.local"]
        assert san.get_values_for_type(x509.IPAddress) == [
            ipaddress.ip_address(a) for a in ("127.0.0.1", "::1", "10.1.2.3")]


def test_init_refuses_to_replace_a_pki_unless_forced(pkidir: Path) -> None:
    before = (pkidir / "ca.pem").read_bytes()
    with pytest.raises(PkiError, match=re.escape(f"{pkidir} already holds a PKI") + ".*--force"):
        pki.init(pkidir)
    assert (pkidir / "ca.pem").read_bytes() == before
    pki.init(pkidir, force=True)
    assert (pkidir / "ca.pem").read_bytes() != before
    assert pki.check(pkidir) == []


def test_a_fresh_pki_has_no_problems_and_ensure_creates_only_once(tmp_path: Path, pkidir: Path) -> None:
    assert pki.check(pkidir) == []
    d = tmp_path / "fresh"
    assert pki.ensure(d) is True
    first = (d / "ca.pem").read_bytes()
    assert pki.ensure(d) is False
    assert (d / "ca.pem").read_bytes() == first
    assert mode(d) == 0o700 and mode(d / ".lock") == 0o600


# Each breakage, and the text check() must report for it (the file it names, what is wrong).
def _mismatched_key(d: Path) -> None:
    shutil.copyfile(d / "motors.key", d / "task.key")


def _foreign_ca(d: Path) -> None:
    pki.write_identity(d, "task", pki.issue_cert(pki.make_ca(), "task"))


def _expired(d: Path) -> None:
    ca = pki.load_ca(d)
    pki.write_identity(d, "task", pki.issue_cert(ca, "task", NOW - dt.timedelta(days=30), NOW - dt.timedelta(days=1)))


def _not_yet_valid(d: Path) -> None:
    ca = pki.load_ca(d)
    pki.write_identity(d, "task", pki.issue_cert(ca, "task", NOW + dt.timedelta(days=1), NOW + dt.timedelta(days=99)))


def _wrong_cn(d: Path) -> None:
    pki.write_identity(d, "task", pki.issue_cert(pki.load_ca(d), "motors"))


def _open_key(d: Path) -> None:
    (d / "task.key").chmod(0o640)


def _missing_key(d: Path) -> None:
    (d / "task.key").unlink()


def _missing_cert(d: Path) -> None:
    (d / "task.pem").unlink()


def _garbage_cert(d: Path) -> None:
    (d / "task.pem").write_text("not a certificate\n")


def _missing_ca(d: Path) -> None:
    (d / "ca.pem").unlink()


BREAKAGES: list[tuple[Callable[[Path], None], str, str]] = [
    (_mismatched_key, "task.key", "does not match the public key of task.pem"),
    (_foreign_ca, "task.pem", "not signed by"),
    (_expired, "task.pem", "expired on"),
    (_not_yet_valid, "task.pem", "not valid before"),
    (_wrong_cn, "task.pem", "common name is motors, must be 'task'"),
    (_open_key, "task.key", "permissions 640 are wider than 600"),
    (_missing_key, "task.key", "missing"),
    (_missing_cert, "task.pem", "missing"),
    (_garbage_cert, "task.pem", "not a PEM certificate"),
    (_missing_ca, "ca.pem", "missing"),
]


@pytest.mark.parametrize(("breakage", "file", "text"), BREAKAGES, ids=[b[0].__name__[1:] for b in BREAKAGES])
def test_check_reports_each_problem_naming_the_file(pkidir: Path, breakage: Callable[[Path], None], file: str,
                                                    text: str) -> None:
    breakage(pkidir)
    problems = pki.check(pkidir)
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"{pkidir / file}: ") and text in problems[0], problems
    assert "\n" not in problems[0]
    assert pki.errors(problems) == problems
    with pytest.raises(PkiError, match=re.escape(text)):
        pki.ensure(pkidir)
    # A service checking only its own role does not trip over another role's broken files (but all trip on ca.pem).
    assert (pki.check(pkidir, roles=("motors",)) == []) == (file != "ca.pem")


def test_an_expiring_cert_is_a_warning_not_an_error(pkidir: Path) -> None:
    ca = pki.load_ca(pkidir)
    pki.write_identity(pkidir, "monitor", pki.issue_cert(ca, "monitor", not_after=NOW + dt.timedelta(days=10)))
    problems = pki.check(pkidir)
    assert len(problems) == 1 and problems[0].startswith(f"warning: {pkidir / 'monitor.pem'}: expires on")
    assert pki.errors(problems) == []
    assert pki.ensure(pkidir) is False


def test_an_open_ca_key_and_a_hospital_pki_without_ca_key(pkidir: Path) -> None:
    (pkidir / "ca.key").chmod(0o644)
    assert pki.check(pkidir) == [f"{pkidir / 'ca.key'}: permissions 644 are wider than 600"]
    (pkidir / "ca.key").unlink()  # a hospital CA keeps its key: the PKI is still valid, but cannot issue here
    assert pki.check(pkidir) == []
    with pytest.raises(PkiError, match=re.escape("ca.key: missing")):
        pki.issue(pkidir, "task")


def test_issue_reissues_one_role_keeping_its_hosts_and_adding_new_ones(pkidir: Path) -> None:
    old_key = (pkidir / "router.key").read_bytes()
    task_pem = (pkidir / "task.pem").read_bytes()
    pki.issue(pkidir, "router", hosts=["Router.Lan", "192.168.1.9"])
    assert (pkidir / "router.key").read_bytes() != old_key and mode(pkidir / "router.key") == 0o600
    assert pki.hosts_of(cert(pkidir, "router")) == [
        "localhost", "127.0.0.1", "::1", "robot.local", "10.1.2.3", "router.lan", "192.168.1.9"]
    assert (pkidir / "task.pem").read_bytes() == task_pem
    pki.issue(pkidir, "router", hosts=["other"], keep_hosts=False)
    assert pki.hosts_of(cert(pkidir, "router")) == ["localhost", "127.0.0.1", "::1", "other"]
    assert pki.check(pkidir) == []
    with pytest.raises(PkiError, match="unknown role 'dentist'"):
        pki.issue(pkidir, "dentist")


def test_cli_init_check_show_issue(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "pki"
    assert pki_cli.main(["init", str(d), "--host", "robot.local", "--days", "90"]) == 0
    out = capsys.readouterr().out
    assert f"wrote 22 files in {d}" in out and "robot.local" in out
    assert "hospital CA" in out and "no ca.key" in out and "swab certs check" in out
    assert cert(d, "task").not_valid_after_utc - NOW < dt.timedelta(days=91)

    assert pki_cli.main(["init", str(d)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds a PKI" in err and "Traceback" not in err

    assert pki_cli.main(["check", str(d)]) == 0
    assert "ok (10 roles)" in capsys.readouterr().out

    assert pki_cli.main(["show", str(d)]) == 0
    out_lines = capsys.readouterr().out.splitlines()
    task = next(ln for ln in out_lines if ln.startswith("task.pem"))
    assert " task " in task and f"{cert(d, 'task').not_valid_after_utc:%Y-%m-%d}" in task and "robot.local" in task

    assert pki_cli.main(["issue", "vision", "--dir", str(d), "--host", "cam.lan"]) == 0
    assert "cam.lan" in capsys.readouterr().out

    (d / "vision.key").unlink()
    assert pki_cli.main(["check", str(d)]) == 1
    cap = capsys.readouterr()
    assert f"{d / 'vision.key'}: missing" in cap.out and "1 problem(s)" in cap.err


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert pki_cli.main(["check", str(tmp_path / "none")]) == 1
    assert f"{tmp_path / 'none' / 'ca.pem'}: missing" in capsys.readouterr().out
    assert pki_cli.main(["show", str(tmp_path / "none")]) == 1
    assert pki_cli.main(["issue", "task", "--dir", str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "Traceback" not in err


def test_swab_certs_routes_to_the_pki_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["certs", "init", str(tmp_path / "pki")]) == 0
    assert cli.main(["certs", "check", str(tmp_path / "pki")]) == 0
    capsys.readouterr()
    assert cli.main(["--help"]) == 0
    assert "certs" in capsys.readouterr().out


def _tls_config(mode: str, d: Path, role: str, endpoint: str) -> zenoh.Config:
    ca, crt, key = pki.role_paths(d, role)
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/link/tls", json.dumps({
        "root_ca_certificate": str(ca), "enable_mtls": True,
        "listen_certificate": str(crt), "listen_private_key": str(key),
        "connect_certificate": str(crt), "connect_private_key": str(key)}))
    return c


def test_zenoh_accepts_the_certificates_for_a_mutual_tls_round_trip(pkidir: Path, tmp_path: Path) -> None:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    got = threading.Event()
    router = zenoh.open(_tls_config("router", pkidir, "router", endpoint))
    sub = None
    try:
        sub = router.declare_subscriber("swab/pki/test", lambda s: got.set())
        client = zenoh.open(_tls_config("client", pkidir, "operator", endpoint))
        try:
            client.put("swab/pki/test", b"hello")
            assert got.wait(10.0), "no sample over the TLS link"
        finally:
            client.close()
        # A client whose identity comes from another CA is refused by the router (mutual TLS).
        foreign = tmp_path / "foreign"
        foreign.mkdir()
        shutil.copyfile(pkidir / "ca.pem", foreign / "ca.pem")
        pki.write_identity(foreign, "operator", pki.issue_cert(pki.make_ca(), "operator"))
        with pytest.raises(zenoh.ZError):
            zenoh.open(_tls_config("client", foreign, "operator", endpoint)).close()
    finally:
        if sub is not None:
            sub.undeclare()
        router.close()
