"""`swab up` starts every service, reports a broken one by name, and leaves no process behind."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from services.common.bus import wait_alive, zenoh_config
from services.common.keys import Keys

from .conftest import ROOT, free_port

pytestmark = pytest.mark.integration


def _config_dir(tmp_path: Path, broken: bool = False) -> Path:
    d = tmp_path / "configs"
    d.mkdir()
    shutil.copy(ROOT / "configs/stack.toml", d / "stack.toml")
    for p in (ROOT / "configs").glob("*.toml"):
        if p.name != "stack.toml":
            shutil.copy(p, d / p.name)
    if broken:
        text = (d / "kinematics.toml").read_text().replace('robot = "configs/robot.toml"', 'robot = "no/such.toml"')
        (d / "kinematics.toml").write_text(text)
    return d


def _pids(log: str) -> list[int]:
    return [int(p) for p in re.findall(r"started \w+ \(pid (\d+)", log)]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _up(cfg_dir: Path, ep: str, tmp_path: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.stack", "--config", str(cfg_dir), "--endpoint", ep,
         "--log-dir", str(tmp_path / "logs")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


class _Reader(threading.Thread):
    """Collects the stack's output and signals when a line containing `needle` appears; `wait` for a pattern."""

    def __init__(self, proc: subprocess.Popen[str], needle: str) -> None:
        super().__init__(daemon=True)
        self.proc, self.needle, self.lines = proc, needle, []
        self.seen = threading.Event()
        self._cv = threading.Condition()
        self.ended = False

    def run(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line)
                self._cv.notify_all()
            if self.needle in line:
                self.seen.set()
        with self._cv:
            self.ended = True
            self._cv.notify_all()

    def text(self) -> str:
        with self._cv:
            return "".join(self.lines)

    def wait(self, pattern: str, timeout_s: float, count: int = 1) -> list[re.Match[str]]:
        """The first `count` matches of `pattern` in the output, waiting for new lines up to `timeout_s`."""
        rx = re.compile(pattern)

        def found() -> list[re.Match[str]] | None:
            ms = [m for m in (rx.search(ln) for ln in self.lines) if m]
            return ms[:count] if len(ms) >= count or self.ended else None

        with self._cv:
            ms = self._cv.wait_for(found, timeout_s) or []
        assert len(ms) >= count, f"{pattern!r} x{count} not in the output within {timeout_s} s:\n{self.text()}"
        return ms


def test_up_starts_every_service_and_stops_cleanly(tmp_path: Path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    up = _up(_config_dir(tmp_path), ep, tmp_path)
    reader = _Reader(up, "stack up on")
    reader.start()
    try:
        assert reader.seen.wait(60), reader.text()
        # The stack's own router: the services' tokens are visible to an outside client.
        client = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[ep]))
        try:
            assert wait_alive(client, [Keys("swab").alive("kinematics")], 10.0) == []
        finally:
            client.close()
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(30)
        reader.join(10)
    out = reader.text()
    assert up.returncode == 0, out
    pids = _pids(out)
    assert pids, out
    assert all(_gone(p) for p in pids), f"processes left behind: {pids}"
    assert "stack stopped" in out


def test_up_names_the_service_that_fails_to_start(tmp_path: Path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    up = _up(_config_dir(tmp_path, broken=True), ep, tmp_path)
    out, _ = up.communicate(timeout=60)
    assert up.returncode == 1, out
    assert "service kinematics exited" in out, out
    assert "no/such.toml" in out, out
    assert all(_gone(p) for p in _pids(out))


def _wait_gone(pids: list[int], timeout_s: float) -> list[int]:
    """Pids still alive after `timeout_s` (process exit has no event to wait on from a non-parent)."""
    import time

    deadline = time.monotonic() + timeout_s
    left = list(pids)
    while left and time.monotonic() < deadline:
        left = [p for p in left if not _gone(p)]
        if left:
            time.sleep(0.1)
    return left


def test_services_stop_when_up_is_killed(tmp_path: Path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    up = _up(_config_dir(tmp_path), ep, tmp_path)
    reader = _Reader(up, "stack up on")
    reader.start()
    assert reader.seen.wait(60), reader.text()
    pids = _pids(reader.text())
    assert pids
    up.kill()  # SIGKILL: no chance to clean up; the services notice their launcher is gone
    up.wait(10)
    left = _wait_gone(pids, 10.0)
    assert not left, f"orphans left after SIGKILL of swab up: {left}"


def test_real_backend_selects_the_hardware_configs():
    from services.motors.config import load_config as motors_config
    from services.stack.config import service_config_path
    from services.vision.config import load_config as vision_config

    assert service_config_path(ROOT / "configs", "motors", "real") == ROOT / "configs/real/motors.toml"
    assert service_config_path(ROOT / "configs", "motors", "sim") == ROOT / "configs/motors.toml"
    # No real variant: the same config under both backends (kinematics has no hardware).
    assert service_config_path(ROOT / "configs", "kinematics", "real") == ROOT / "configs/kinematics.toml"
    assert type(motors_config(str(ROOT / "configs/real/motors.toml")).backend).__name__ == "SerialBackendConfig"
    v = vision_config(str(ROOT / "configs/real/vision.toml")).vision
    assert (type(v.camera).__name__, type(v.sensor).__name__) == ("OpenCvCameraConfig", "SerialSensorConfig")
