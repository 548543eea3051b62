"""Who may connect to the secure router: only a client with a certificate of the deployment's CA, valid now.

A router process (mutual TLS, its audit) on a free port; clients without a certificate, with one from another
CA, with an expired one, in plain TCP: none connects, our error says why, and the router's log says so too.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography.hazmat.primitives.serialization import Encoding

from services.common import pki, tls
from services.common.bus import BusConfig, BusError, open_session, wait_alive
from services.common.launch import RouterProcess
from services.common.pki_certs import issue_cert, make_ca, now_utc, write_identity

from .conftest import free_port
from .secure_util import wait_for

pytestmark = pytest.mark.integration

REFUSED = "TLS handshake refused: "


class Router:
    def __init__(self, tmp: Path) -> None:
        self.pki = tmp / "pki"
        pki.init(self.pki)
        self.port = free_port()
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        self.proc = RouterProcess(self.endpoint, tmp / "logs", extra=["--pki", str(self.pki)])
        self.proc.wait_ready()

    def refusals(self) -> list[str]:
        return [ln.split(REFUSED, 1)[1] for ln in self.proc.output().splitlines() if REFUSED in ln]

    def wait_refused(self, n_before: int, words: str) -> None:
        """Until a handshake refusal naming `words` is logged after the first `n_before` ones."""
        wait_for(lambda: [r for r in self.refusals()[n_before:] if words in r], 10,
                 f"the router to log a refused handshake ({words})")


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Router]:
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("SWAB_INSECURE", raising=False)
        r = Router(tmp_path_factory.mktemp("router"))
        try:
            yield r
        finally:
            assert r.proc.stop() == 0, r.proc.output()[-2000:]
    out = r.proc.output()
    assert "access control: 0 denied;" in out and "(totals at exit)" in out, out[-1000:]


@pytest.fixture(autouse=True)
def _secure(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SWAB_INSECURE", raising=False)


def _raw(connect: str, link_tls: dict | None) -> zenoh.Config:
    """A client config written by hand, bypassing every check of ours."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([connect]))
    c.insert_json5("scouting/multicast/enabled", "false")
    if link_tls is not None:
        c.insert_json5("transport/link/tls", json.dumps(link_tls))
    return c


def _cannot_open(cfg: zenoh.Config) -> None:
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(cfg).close()


def _identity_dir(tmp: Path, name: str, ca_pem: Path, ident: pki.Identity, role: str = "operator") -> Path:
    d = tmp / name
    d.mkdir(mode=0o700)
    shutil.copy(ca_pem, d / "ca.pem")
    write_identity(d, role, ident)
    return d


def _bus(router: Router, d: Path) -> BusConfig:
    return BusConfig(connect=[router.endpoint], pki=str(d))


def test_a_valid_client_connects_and_meets_another(router: Router) -> None:
    op = open_session(_bus(router, router.pki), "operator")
    motors = open_session(_bus(router, router.pki), "motors")
    try:
        tok = motors.liveliness().declare_token("swab/alive/motors")
        assert wait_alive(op, ["swab/alive/motors"], 10.0) == []
        tok.undeclare()
    finally:
        motors.close()
        op.close()
    assert "handshake succeeds" in tls.diagnose(router.endpoint, router.pki, "operator")


def test_a_client_without_a_certificate_cannot_connect(router: Router, tmp_path: Path) -> None:
    n = len(router.refusals())
    _cannot_open(_raw(router.endpoint, {"root_ca_certificate": str(router.pki / "ca.pem")}))
    router.wait_refused(n, "peer sent no certificates")
    # Ours does not even try without the role's files, and names the missing one.
    d = tmp_path / "ca-only"
    d.mkdir(mode=0o700)
    shutil.copy(router.pki / "ca.pem", d / "ca.pem")
    with pytest.raises(BusError, match=r"identity 'operator' in .*operator\.pem: missing"):
        open_session(_bus(router, d), "operator")
    with pytest.raises(BusError, match=r"no PKI at .*\(ca\.pem missing\).*swab certs init"):
        open_session(_bus(router, tmp_path / "nothing"), "operator")


def test_a_certificate_from_another_ca_cannot_connect(router: Router, tmp_path: Path) -> None:
    # Another hospital's CA (another name): the router does not know the issuer.
    other = make_ca("Other Hospital CA")
    d = _identity_dir(tmp_path, "other-ca", router.pki / "ca.pem", issue_cert(other, "operator"))
    n = len(router.refusals())
    _cannot_open(_raw(router.endpoint, tls.tls_settings(d, "operator", listen=False)))
    router.wait_refused(n, "invalid peer certificate")
    assert "another CA" in tls.diagnose(router.endpoint, d, "operator")
    with pytest.raises(BusError, match=r"operator\.pem: not signed by .*ca\.pem"):
        open_session(_bus(router, d), "operator")  # checked before connecting
    # Its CA first in a bundle with the deployment's (the local check reads the first): it trusts the router,
    # the router does not trust it, and our error gives the router's verdict in words.
    (d / "ca.pem").write_bytes(other.cert.public_bytes(Encoding.PEM) + (router.pki / "ca.pem").read_bytes())
    n = len(router.refusals())
    with pytest.raises(BusError, match=r"cannot open zenoh session as operator .*; the router does not trust this "
                                       r"certificate's issuer \(a certificate from another CA\)"):
        open_session(_bus(router, d), "operator")
    router.wait_refused(n, "invalid peer certificate")
    # Another deployment's local CA: the same name, another key; the signature fails.
    twin = make_ca()
    d = _identity_dir(tmp_path, "twin-ca", router.pki / "ca.pem", issue_cert(twin, "operator"))
    n = len(router.refusals())
    _cannot_open(_raw(router.endpoint, tls.tls_settings(d, "operator", listen=False)))
    router.wait_refused(n, "BadSignature")
    assert "another CA of the same name" in tls.diagnose(router.endpoint, d, "operator")
    # A whole other deployment (its CA, its certificates): it does not trust this router either, and says so.
    d = tmp_path / "elsewhere"
    pki.init(d)
    n = len(router.refusals())
    with pytest.raises(BusError, match="does not trust the router's certificate") as exc:
        open_session(_bus(router, d), "operator")
    assert "cannot open zenoh session as operator" in str(exc.value) and router.endpoint in str(exc.value)
    router.wait_refused(n, "received fatal alert")  # the client's verdict on the router


def test_an_expired_certificate_cannot_connect(router: Router, tmp_path: Path) -> None:
    now = now_utc()
    expired = issue_cert(pki.load_ca(router.pki), "operator", not_before=now - dt.timedelta(days=30),
                         not_after=now - dt.timedelta(days=1))
    d = _identity_dir(tmp_path, "expired", router.pki / "ca.pem", expired)
    with pytest.raises(BusError, match=r"operator\.pem: expired on"):
        open_session(_bus(router, d), "operator")  # checked before connecting
    n = len(router.refusals())
    _cannot_open(_raw(router.endpoint, tls.tls_settings(d, "operator", listen=False)))
    router.wait_refused(n, "certificate expired")
    assert tls.diagnose(router.endpoint, d, "operator") == "the router rejected this certificate as expired"


def test_plain_tcp_against_the_tls_router_fails(router: Router) -> None:
    tcp = f"tcp/127.0.0.1:{router.port}"
    n = len(router.refusals())
    _cannot_open(_raw(tcp, None))
    router.wait_refused(n, "corrupt message")
    with pytest.raises(BusError, match="cannot open zenoh session as operator"):
        open_session(BusConfig(connect=[tcp], insecure=True), "operator")


def test_a_secure_client_refuses_a_tcp_endpoint_unless_insecure(router: Router, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    tcp = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(BusError, match=r"'tcp/127\.0\.0\.1:\d+' is not TLS: use tls/HOST:PORT .* --insecure"):
        open_session(BusConfig(connect=[tcp], pki=str(router.pki)), "operator")
    # A development router in plain TCP: reachable with the explicit switch, either way it is given.
    plain = RouterProcess(tcp, tmp_path, extra=["--insecure"])
    try:
        plain.wait_ready()
        a = open_session(BusConfig(connect=[tcp], insecure=True), "operator")
        monkeypatch.setenv("SWAB_INSECURE", "1")
        b = open_session(BusConfig(connect=[tcp]), "motors")
        try:
            tok = b.liveliness().declare_token("swab/alive/motors")
            assert wait_alive(a, ["swab/alive/motors"], 10.0) == []
            tok.undeclare()
        finally:
            b.close()
            a.close()
    finally:
        assert plain.stop() == 0
    assert tls.INSECURE_WARNING.split(" --")[0] in plain.output()
