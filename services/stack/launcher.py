"""Start the embedded router and every service as a process; wait for their tokens; stop them all."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import zenoh

from services.common.bus import BusConfig, open_session
from services.common.keys import Keys
from services.common.launch import ServiceProcess, open_router
from services.common.messages import CodecError, decode
from services.task.messages import TaskState

from .config import Backend, StackConfig, service_config_path

log = logging.getLogger(__name__)


class StackError(RuntimeError):
    pass


class Stack:
    """The running stack. `start()` raises StackError naming the service that failed to come up."""

    def __init__(
        self, cfg: StackConfig, config_dir: str | Path, backend: Backend, log_dir: str | Path,
        endpoint: str | None = None, extra_args: dict[str, list[str]] | None = None,
    ) -> None:
        self.cfg = cfg
        self.config_dir = Path(config_dir)
        self.backend = backend
        self.log_dir = Path(log_dir)
        self.endpoint = endpoint or cfg.stack.router_endpoint
        self.keys = Keys(cfg.bus.prefix)
        self.names = [s.name for s in cfg.stack.services if backend in s.backends]
        self.extra_args = extra_args or {}
        self.procs: dict[str, ServiceProcess] = {}
        self.router: zenoh.Session | None = None
        self.session: zenoh.Session | None = None
        self.alive: set[str] = set()
        self._cv = threading.Condition()
        self._token_sub: object | None = None
        self._task_sub: object | None = None
        self.task_state: TaskState | None = None

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            self._cv.notify_all()

    def _on_task(self, sample: zenoh.Sample) -> None:
        try:
            self.task_state = decode(sample.payload.to_bytes(), TaskState)
        except CodecError:
            return

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        router_cfg = self.cfg.stack.router_config
        try:
            self.router = open_router(self.endpoint, router_cfg)
        except Exception as exc:
            raise StackError(f"cannot start the embedded router on {self.endpoint}: {exc}") from exc
        self.session = open_session(BusConfig(prefix=self.cfg.bus.prefix, zenoh=self.cfg.bus.zenoh,
                                              connect=[self.endpoint]))
        self._token_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive("*"), self._on_token, history=True)
        self._task_sub = self.session.declare_subscriber(self.keys.task_state, self._on_task)
        for name in self.names:
            cfg_path = service_config_path(self.config_dir, name, self.backend)
            if not cfg_path.is_file():
                raise StackError(f"service {name}: config {cfg_path} does not exist")
            self.procs[name] = ServiceProcess(
                name, cfg_path, self.endpoint, extra=["--prefix", self.cfg.bus.prefix, *self.extra_args.get(name, [])],
                log_dir=self.log_dir)
            log.info("started %s (pid %d, config %s)", name, self.procs[name].proc.pid, cfg_path)
        self._wait_all()

    def _wait_all(self) -> None:
        deadline = time.monotonic() + self.cfg.stack.start_timeout_s
        with self._cv:
            while True:
                dead = self.dead()
                if dead:
                    name = dead[0]
                    tail = "\n".join(self.procs[name].output().splitlines()[-15:])
                    raise StackError(f"service {name} exited with code {self.procs[name].proc.returncode} "
                                     f"during start-up; its log ({self.procs[name].log_path}) ends:\n{tail}")
                missing = [n for n in self.names if n not in self.alive]
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise StackError(f"service(s) {', '.join(missing)} not alive within "
                                     f"{self.cfg.stack.start_timeout_s:.0f} s (logs in {self.log_dir})")
                self._cv.wait(min(left, 0.2))

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if not p.alive()]

    def stop(self) -> dict[str, int]:
        """Stop services in reverse start order; returns each exit code. Safe to call twice."""
        codes: dict[str, int] = {}
        for name in reversed(list(self.procs)):
            codes[name] = self.procs[name].stop(self.cfg.stack.stop_timeout_s)
        for sub in (self._token_sub, self._task_sub):
            if sub is not None:
                sub.undeclare()  # type: ignore[attr-defined]
        self._token_sub = self._task_sub = None
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.router is not None:
            self.router.close()
            self.router = None
        return codes

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
