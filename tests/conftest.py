"""Shared fixtures: a Zenoh router per test on a free loopback port, and services run as real processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from services.common.bus import wait_alive, zenoh_config
from services.common.keys import Keys

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def endpoint() -> Iterator[str]:
    """A router (a Python session in router mode) on its own port, for one test."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config(ROOT / "configs/zenoh/router.json5", listen=[ep]))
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


class ServiceProcess:
    """A service started with `python -m services.<name>`; stopped with SIGTERM and checked to exit 0."""

    def __init__(self, name: str, config: str | Path, endpoint: str, extra: list[str] | None = None) -> None:
        self.name = name
        cmd = [sys.executable, "-m", f"services.{name}", "--config", str(config), "--connect", endpoint]
        self.log_path = Path(os.environ.get("PYTEST_TMP", "/tmp")) / f"swab-{name}-{os.getpid()}-{id(self)}.log"
        self._log = open(self.log_path, "w+b")  # noqa: SIM115 - lives as long as the process
        self.proc = subprocess.Popen(cmd + (extra or []), cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"{self.name} did not stop on SIGTERM within {timeout} s:\n{self.output()}")
        self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()
        self._log.close()


@pytest.fixture
def start_service(endpoint: str, session: zenoh.Session, keys: Keys) -> Iterator:
    """Start a service process and wait for its liveliness token; every one is stopped at teardown."""
    started: list[ServiceProcess] = []

    def start(name: str, config: str | Path | None = None, timeout: float = 20.0, **kw: object) -> ServiceProcess:
        sp = ServiceProcess(name, config or ROOT / f"configs/{name}.toml", endpoint, **kw)  # type: ignore[arg-type]
        started.append(sp)
        missing = wait_alive(session, [keys.alive(name)], timeout)
        if missing:
            code = sp.proc.poll()
            raise AssertionError(f"{name} not alive within {timeout} s (exit code {code}):\n{sp.output()}")
        return sp

    yield start
    errors = []
    for sp in reversed(started):
        if sp.proc.poll() is None or not sp._log.closed:
            rc = sp.stop()
            if rc != 0:
                errors.append(f"{sp.name} exited with {rc}:\n{sp.output()}")
    assert not errors, "\n".join(errors)
