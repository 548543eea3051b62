"""Compose starts in any order: a session or a service started before its router connects when it comes up,
and the health checks compose runs pass (services/common/health.py, configs/zenoh/client.json5)."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import tomllib

import pytest
import tomli_w
import zenoh

from services.common import health, pki
from services.common.bus import BusConfig, BusError, open_session, wait_alive, zenoh_config
from services.common.keys import Keys
from services.common.launch import RouterProcess, ServiceProcess, open_router
from services.common.tls import INSECURE_ENV

from .conftest import ROOT, free_port

pytestmark = pytest.mark.integration


def open_in_thread(cfg: zenoh.Config) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def run() -> None:
        try:
            out["session"] = zenoh.open(cfg)
        except Exception as exc:
            out["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def test_a_session_opened_before_the_router_connects_when_it_comes_up():
    ep = f"tcp/127.0.0.1:{free_port()}"
    opening, out = open_in_thread(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[ep]))
    opening.join(0.5)
    assert opening.is_alive() and not out, f"the session must be waiting for its router: {out}"
    router = open_router(ep)
    token = None
    try:
        opening.join(20)
        assert "session" in out, f"the session did not connect once the router came up: {out}"
        # A round trip through the router: the router's token is seen by the client that waited.
        key = Keys("swab").alive("router-under-test")
        token = router.liveliness().declare_token(key)
        assert wait_alive(out["session"], [key], 10) == []
    finally:
        if token is not None:
            token.undeclare()
        if "session" in out:
            out["session"].close()
        router.close()


def test_a_command_does_not_wait_for_a_router():
    ep = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(BusError, match="Unable to connect"):
        open_session(BusConfig(connect=[ep]))
    # One attempt, not client.json5's 30 s wait (generous bound for a loaded machine).
    assert time.monotonic() - t0 < 10


def wait_until(pred, timeout_s: float, what: str):
    """Poll `pred` (a log file, a readiness file: nothing to wait on) until truthy; AssertionError at the end."""
    deadline = time.monotonic() + timeout_s
    pause = threading.Event()
    while not (v := pred()):
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        pause.wait(0.05)
    return v


def test_a_service_started_before_its_router_comes_up_healthy(tmp_path, monkeypatch):
    ep = f"tcp/127.0.0.1:{free_port()}"
    ready = tmp_path / "ready"
    monkeypatch.setenv(health.ENV, str(ready))
    sp = ServiceProcess("kinematics", ROOT / "configs/kinematics.toml", ep, log_dir=tmp_path)
    router = None
    client = None
    try:
        # open_session's line before zenoh.open: the service is trying to reach a router that is not there.
        wait_until(lambda: "kinematics: connecting to" in sp.output() or not sp.alive(), 60, "the session to open")
        assert sp.alive(), sp.output()
        assert not health.check_file(ready)[0]
        router = open_router(ep)
        client = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[ep]))
        assert wait_alive(client, [Keys("swab").alive("kinematics")], 60) == [], sp.output()
        wait_until(lambda: health.check_file(ready)[0], 10, "the readiness file")
        out = subprocess.run([sys.executable, "-m", "services.common.health", "--listening", ep.rsplit(":", 1)[1]],
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert out.returncode == 0, out.stdout
        assert sp.stop() == 0, sp.output()
        assert not ready.exists(), "a stopped service leaves no readiness file behind"
    finally:
        if sp.alive():
            sp.kill()
        if client is not None:
            client.close()
        if router is not None:
            router.close()


def test_over_mutual_tls_as_compose_runs_it(tmp_path, monkeypatch):
    """The compose order reversed: a service with its certificate first, then the project's TLS router (the
    `real` profile); the service connects, its health check passes, and the router's port check too. The
    router's audit logs no refused handshake: the port check does not connect."""
    monkeypatch.delenv(INSECURE_ENV, raising=False)
    pki_dir = tmp_path / "pki"
    pki.init(pki_dir)
    ep = f"tls/127.0.0.1:{free_port()}"
    ready = tmp_path / "ready"
    monkeypatch.setenv(health.ENV, str(ready))
    sp = ServiceProcess("kinematics", ROOT / "configs/kinematics.toml", ep, log_dir=tmp_path,
                        extra=["--pki", str(pki_dir)])
    router = None
    try:
        # open_session's line before zenoh.open: the service is waiting for a router that is not there yet.
        wait_until(lambda: "kinematics: connecting to" in sp.output() or not sp.alive(), 60, "the session to open")
        assert sp.alive() and not ready.exists(), sp.output()
        router = RouterProcess(ep, tmp_path, extra=["--pki", str(pki_dir), "--profile", "real"])
        router.wait_ready()
        wait_until(lambda: health.check_file(ready)[0] or not sp.alive(), 60, "the readiness file")
        assert sp.alive(), sp.output()
        port = ep.rsplit(":", 1)[1]
        for _ in range(3):
            out = subprocess.run([sys.executable, "-m", "services.common.health", "--listening", port], cwd=ROOT,
                                 capture_output=True, text=True, timeout=30)
            assert out.returncode == 0, out.stdout
        assert sp.stop() == 0, sp.output()
        assert "handshake refused" not in router.output(), router.output()
    finally:
        if sp.alive():
            sp.kill()
        if router is not None:
            router.stop()


def test_a_service_whose_router_never_comes_exits_1_to_be_restarted(tmp_path):
    """After client.json5's bound (here shortened to 1 s) the service gives up with one line and exit code 1:
    compose's `restart: on-failure` starts it again, `swab up` restarts it with back-off."""
    text = (ROOT / "configs/zenoh/client.json5").read_text()
    assert "timeout_ms: 30000," in text
    client = tmp_path / "client.json5"
    client.write_text(text.replace("timeout_ms: 30000,", "timeout_ms: 1000,"))
    cfg = tomllib.loads((ROOT / "configs/kinematics.toml").read_text())
    cfg["bus"]["zenoh"] = str(client)
    cfg["kinematics"]["robot"] = str(ROOT / cfg["kinematics"]["robot"])
    (tmp_path / "kinematics.toml").write_text(tomli_w.dumps(cfg))
    sp = ServiceProcess("kinematics", tmp_path / "kinematics.toml", f"tcp/127.0.0.1:{free_port()}",
                        log_dir=tmp_path)
    try:
        assert sp.proc.wait(60) == 1, sp.output()
    finally:
        if sp.alive():
            sp.kill()
    log = sp.output()
    assert "kinematics: connecting to" in log and "Unable to connect" in log and "Timeout" in log, log
    assert "Traceback" not in log, log
