"""Run services as child processes (never forked after a Zenoh session exists) and stop them cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import zenoh

from .bus import zenoh_config

ROOT = Path(__file__).resolve().parents[2]


class ServiceProcess:
    """`python -m services.<name> --config ... --connect ...` with its output in a log file.

    subprocess uses fork+exec (or posix_spawn), so the child starts a fresh interpreter and never
    inherits the parent's Zenoh session.
    """

    def __init__(
        self, name: str, config: str | Path, endpoint: str, extra: list[str] | None = None,
        log_dir: str | Path | None = None,
    ) -> None:
        self.name = name
        cmd = [sys.executable, "-m", f"services.{name}", "--config", str(config), "--connect", endpoint]
        d = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="swab-"))
        d.mkdir(parents=True, exist_ok=True)
        self.log_path = d / f"{name}.log"
        self._log = open(self.log_path, "w+b")  # noqa: SIM115 - lives as long as the process
        env = {**os.environ, "SWAB_PARENT_PID": str(os.getpid())}
        self.proc = subprocess.Popen(cmd + (extra or []), cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=env)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after `timeout`; returns the exit code (negative for a signal)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()
        if not self._log.closed:
            self._log.close()


def open_router(endpoint: str, config: str | Path = ROOT / "configs/zenoh/router.json5") -> zenoh.Session:
    """The embedded router: a Python session in router mode routes between clients, no zenohd needed."""
    return zenoh.open(zenoh_config(config, listen=[endpoint]))
