"""Chaos bench: the simulated stack as separate processes, the router included, to kill, freeze and restart.

The service list and order come from the stack config (`configs/stack.toml`, the `sim` backend), the configs
are the integration tests' fast procedure (`tests/stack_util.config_dir`, FAST). The router is its own
process (`python -m services.stack.router`, or a `python -c` around `open_router` where that module does
not exist yet), so it can be killed like any service.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchutil import free_port

from services.common.launch import ROOT, ServiceProcess
from services.stack.config import load_stack, service_config_path
from tests.stack_util import config_dir

ROUTER = "router"




class Router:
    """A Zenoh router in its own process; `start()` returns once its port accepts connections."""

    def __init__(self, endpoint: str, log_dir: Path) -> None:
        self.endpoint = endpoint
        self.log_dir = log_dir
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.log_path = log_dir / "router.log"

    def start(self, timeout_s: float = 20.0) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if (ROOT / "services/stack/router.py").is_file():
            cmd = [sys.executable, "-m", "services.stack.router", "--listen", self.endpoint]
        else:
            cmd = [sys.executable, "-c", "import sys, threading\nfrom services.common.launch import open_router\n"
                   "r = open_router(sys.argv[1])\nthreading.Event().wait()", self.endpoint]
        self.starts += 1
        log = open(self.log_path, "ab")  # noqa: SIM115 - handed to the child
        log.write(f"--- start {self.starts} ---\n".encode())
        log.flush()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "SWAB_PARENT_PID": str(os.getpid())})
        log.close()
        host, port = self.endpoint.removeprefix("tcp/").rsplit(":", 1)
        deadline = time.monotonic() + timeout_s
        while True:  # the listening port is the readiness signal
            if self.proc.poll() is not None:
                raise RuntimeError(f"router exited with {self.proc.returncode}: {self.log_path.read_text()[-1500:]}")
            try:
                socket.create_connection((host, int(port)), timeout=0.2).close()
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"router not listening on {self.endpoint} within {timeout_s} s") from None
                time.sleep(0.05)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


class ChaosStack:
    """Router + every service of the stack config; any of them can be killed, frozen, thawed or restarted."""

    def __init__(self, tmp: Path, overrides: dict[str, dict[str, Any]] | None = None) -> None:
        self.tmp = tmp
        self.cfg_dir = config_dir(tmp, overrides or {})
        st = load_stack(self.cfg_dir)
        self.prefix = st.bus.prefix
        self.names = [s.name for s in st.stack.services if "sim" in s.backends]
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log_dir = tmp / "logs"
        self.ledger = tmp / "ledger.sqlite"
        self.router = Router(self.endpoint, self.log_dir)
        self.procs: dict[str, ServiceProcess] = {}
        self.restarts: dict[str, int] = {}
        self.frozen: set[str] = set()

    def extra(self, name: str) -> list[str]:
        args = ["--prefix", self.prefix]
        if name == "monitor":  # no viewer, no server: a file only, like the tests
            args += ["--save", str(self.tmp / "monitor.rrd"), "--no-serve", "--no-spawn"]
        return args

    def start_all(self) -> None:
        self.router.start()
        for name in self.names:
            self.start(name)

    def start(self, name: str) -> None:
        n = self.restarts.get(name, 0)
        # A restarted service logs into its own directory: the dead one's log is evidence.
        d = self.log_dir if n == 0 else self.log_dir / f"restart{n}"
        self.procs[name] = ServiceProcess(name, service_config_path(self.cfg_dir, name, "sim"), self.endpoint,
                                          extra=self.extra(name), log_dir=d)

    def pid(self, target: str) -> int:
        return self.router.pid if target == ROUTER else self.procs[target].proc.pid

    def kill(self, target: str) -> None:
        os.kill(self.pid(target), signal.SIGKILL)
        if target == ROUTER:
            assert self.router.proc is not None
            self.router.proc.wait()
        else:
            self.procs[target].proc.wait()

    def freeze(self, target: str) -> None:
        os.kill(self.pid(target), signal.SIGSTOP)
        self.frozen.add(target)

    def thaw(self, target: str) -> None:
        os.kill(self.pid(target), signal.SIGCONT)
        self.frozen.discard(target)

    def restart(self, target: str) -> None:
        if target == ROUTER:
            self.router.start()
            return
        self.restarts[target] = self.restarts.get(target, 0) + 1
        self.start(target)

    def log_paths(self, name: str) -> list[Path]:
        """Every log the service wrote, the first process's first."""
        paths = [self.log_dir / f"{name}.log"]
        paths += [self.log_dir / f"restart{k}" / f"{name}.log" for k in range(1, self.restarts.get(name, 0) + 1)]
        return [p for p in paths if p.is_file()]

    def stop_all(self) -> dict[str, int | None]:
        for t in list(self.frozen):
            self.thaw(t)
        codes: dict[str, int | None] = {}
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            codes[name] = p.proc.returncode if not p.alive() else p.stop(10.0)
        codes[ROUTER] = self.router.stop()
        return codes
