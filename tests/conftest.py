"""Shared fixtures: a Zenoh router per test on a free loopback port, and services run as real processes."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from services.common import realtime
from services.common.bus import wait_alive, zenoh_config
from services.common.keys import Keys
from services.common.launch import ServiceProcess, open_router

ROOT = Path(__file__).resolve().parents[1]
# The suite's services and sessions run in plain TCP: SWAB_INSECURE=1 is the explicit development switch
# (docs/security.md), inherited by every service process a test starts. tests/test_security_*.py unset it
# (monkeypatch) and run the secure stack: certificates, mutual TLS and the generated access control.
os.environ.setdefault("SWAB_INSECURE", "1")
# The test process's Zenoh runtime (its in-process routers and client sessions) at real-time priority,
# as the robot's router is (docs/timing.md); its Python threads, the tests themselves, stay normal. The
# runtime starts with the first session of the process and is shared by every later one.
def _start_zenoh_runtime() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with realtime.elevated("router"):
        open_router(f"tcp/127.0.0.1:{port}").close()


_start_zenoh_runtime()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session", autouse=True)
def cpu_hog() -> Iterator[None]:
    """`SWAB_CPU_HOG=1` (`make test-hog`): one CPU hog per core for the whole session, so the suite proves it
    holds on a busy machine; stopped at the end, even on failure. Busy Python loops that also quit when pytest
    is gone (`SWAB_CPU_HOG=stress-ng`: `stress-ng --cpu N` instead)."""
    mode = os.environ.get("SWAB_CPU_HOG", "")
    # Under pytest-xdist each worker is a session: the first one starts the hogs, so one per core in all.
    if mode in ("", "0") or os.environ.get("PYTEST_XDIST_WORKER", "gw0") != "gw0":
        yield
        return
    n = os.cpu_count() or 1
    if mode == "stress-ng" and shutil.which("stress-ng"):
        hogs = [subprocess.Popen(["chrt", "--other", "0", "stress-ng", "--cpu", str(n), "--timeout", "4h", "-q"])]
    else:
        # At normal priority, whatever the test process runs at: the hog competes with every normal process.
        loop = ("import os\nos.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\np = os.getppid()\n"
                "while os.getppid() == p:\n    for _ in range(2_000_000):\n        pass\n")
        hogs = [subprocess.Popen([sys.executable, "-c", loop]) for _ in range(n)]
    try:
        yield
    finally:
        for h in hogs:
            h.terminate()
        for h in hogs:
            try:
                h.wait(10)
            except subprocess.TimeoutExpired:
                h.kill()
                h.wait()


@pytest.fixture
def endpoint() -> Iterator[str]:
    """A router (a Python session in router mode) on its own port, for one test."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(ep)
    try:
        yield ep
    finally:
        router.close()


@pytest.fixture
def session(endpoint: str) -> Iterator[zenoh.Session]:
    s = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[endpoint]))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def keys() -> Keys:
    return Keys("swab")


@pytest.fixture
def start_service(endpoint: str, session: zenoh.Session, keys: Keys, tmp_path: Path) -> Iterator:
    """Start a service process and wait for its liveliness token; every one is stopped at teardown."""
    started: list[ServiceProcess] = []

    def start(name: str, config: str | Path | None = None, timeout: float = 20.0, **kw: object) -> ServiceProcess:
        sp = ServiceProcess(name, config or ROOT / f"configs/{name}.toml", endpoint, log_dir=tmp_path, **kw)  # type: ignore[arg-type]
        started.append(sp)
        missing = wait_alive(session, [keys.alive(name)], timeout)
        if missing:
            code = sp.proc.poll()
            raise AssertionError(f"{name} not alive within {timeout} s (exit code {code}):\n{sp.output()}")
        return sp

    yield start
    errors = []
    for sp in reversed(started):
        if sp.alive():
            rc = sp.stop()
            if rc != 0:
                errors.append(f"{sp.name} exited with {rc} on SIGTERM:\n{sp.output()}")
    assert not errors, "\n".join(errors)
