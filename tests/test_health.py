"""The container health check (services/common/health.py): the readiness file and the router's listening port."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from services.common import health

from .conftest import ROOT


def check_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """`python -m services.common.health ...` as Docker runs it: a fresh interpreter, its exit code and line."""
    return subprocess.run([sys.executable, "-m", "services.common.health", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=30, env={k: v for k, v in os.environ.items() if k != health.ENV})


def fresh(path: Path, connected: bool = True) -> health.Readiness:
    r = health.Readiness(path, "kinematics", lambda: connected).start()
    assert r.written.wait(10), "the readiness thread never wrote"
    return r


def test_a_fresh_file_is_healthy_and_undeclare_removes_it(tmp_path):
    path = tmp_path / "ready"
    r = fresh(path)
    try:
        ok, why = health.check_file(path)
        assert ok, why
        assert "kinematics" in why
        assert health.cli(["--file", str(path)]) == health.HEALTHY
    finally:
        r.undeclare()
    assert not path.exists(), "a closed node must not look ready"
    assert health.cli(["--file", str(path)]) == health.UNHEALTHY


def test_the_file_is_refreshed_while_connected(tmp_path):
    path = tmp_path / "ready"
    r = health.Readiness(path, "motors", lambda: True, refresh_s=0.05).start()
    try:
        assert r.written.wait(10)
        os.utime(path, (1.0, 1.0))  # made stale by hand: the next refresh must renew it
        r.written.clear()
        assert r.written.wait(10)
        assert health.check_file(path)[0]
    finally:
        r.undeclare()


def test_missing_file_is_unhealthy(tmp_path):
    ok, why = health.check_file(tmp_path / "nothing")
    assert not ok and "no readiness file" in why


def test_a_stale_file_is_unhealthy(tmp_path):
    path = tmp_path / "ready"
    # Written once, then not again for an hour: as a frozen process or a session off the bus leaves it.
    r = health.Readiness(path, "platform", lambda: True, refresh_s=3600).start()
    try:
        assert r.written.wait(10)
        ok, why = health.check_file(path, max_age_s=health.MAX_AGE_S, now=time.time() + health.MAX_AGE_S + 1)
        assert not ok and "old" in why
        assert health.check_file(path, now=time.time() + health.MAX_AGE_S - 1)[0]
    finally:
        r.undeclare()


def test_a_file_left_by_a_process_that_is_gone_is_unhealthy(tmp_path):
    # A restarted container keeps /tmp: the file of the run before must not pass for the new process.
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    path = tmp_path / "ready"
    path.write_text(f"vision {done.stdout.strip()} 12345\n")
    ok, why = health.check_file(path)
    assert not ok and "gone" in why
    # This process, but another start time: a pid reused by the restarted container's service.
    path.write_text(f"vision {os.getpid()} 1\n")
    ok, why = health.check_file(path)
    assert not ok and "gone" in why


def test_no_file_while_not_connected(tmp_path):
    path = tmp_path / "ready"
    asked = threading.Event()

    def connected() -> bool:
        asked.set()
        return False

    r = health.Readiness(path, "task", connected).start()
    try:
        assert asked.wait(10)
    finally:
        r.undeclare()  # joins the thread: its first cycle is over
    assert not path.exists() and not r.written.is_set()


def test_announce_only_in_containers(tmp_path, monkeypatch):
    session = SimpleNamespace(info=SimpleNamespace(routers_zid=lambda: ["zid"]))
    monkeypatch.delenv(health.ENV, raising=False)
    assert health.announce("sim", session) is None
    path = tmp_path / "ready"
    monkeypatch.setenv(health.ENV, str(path))
    r = health.announce("sim", session)
    assert r is not None
    try:
        assert r.written.wait(10) and health.check_file(path)[0]
    finally:
        r.undeclare()


def test_listening_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert not health.check_listening(port)[0], "bound but not listening"
        s.listen()
        ok, why = health.check_listening(port)
        assert ok, why
        assert health.cli(["--listening", str(port)]) == health.HEALTHY
    assert health.cli(["--listening", str(port)]) == health.UNHEALTHY


def test_the_command_docker_runs(tmp_path):
    path = tmp_path / "ready"
    r = fresh(path)
    try:
        out = check_cli("--file", str(path))
        assert out.returncode == 0 and "ready" in out.stdout, out
    finally:
        r.undeclare()
    out = check_cli("--file", str(path))
    assert out.returncode == 1 and len(out.stdout.splitlines()) == 1, out
    out = check_cli()
    assert out.returncode == 1 and health.ENV in out.stdout, out


def test_the_check_imports_no_zenoh():
    # Run every 3 s in every container: a fresh interpreter must stay cheap (the standard library only).
    code = ("import sys, services.common.health; bad = [m for m in ('zenoh', 'numpy', 'msgspec') if m in sys.modules];"
            " sys.exit(bool(bad) and f'imports {bad}')")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr


@pytest.mark.parametrize("content", ["", "garbage", "name notapid x"])
def test_odd_contents_are_judged_by_age(tmp_path, content):
    path = tmp_path / "ready"
    path.write_text(content)
    assert health.check_file(path)[0]
    assert not health.check_file(path, now=time.time() + 60)[0]
