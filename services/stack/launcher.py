"""Start the router (or join an external one) and every service as a process; wait for their tokens; stop them."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from services.common import realtime, tls
from services.common.bus import BusConfig, BusError, open_session
from services.common.keys import Keys
from services.common.launch import ServiceProcess, open_router, security_args
from services.common.messages import CodecError, decode
from services.common.zenoh_log import RouterAudit
from services.interfaces.task import TaskState

from .config import Backend, RouterMode, StackConfig, service_config_path
from .supervise import RestartPolicy, Supervisor

log = logging.getLogger(__name__)

TOKEN_CHANNEL = 1024  # token changes waiting for the reader: far above the stack's few dozen at start-up


class StackError(RuntimeError):
    pass


class Stack:
    """The running stack. `start()` raises StackError naming the service that failed to come up.

    `router` overrides `[stack].router`: `embedded` opens the router in this process, `external` connects to
    one already listening on `endpoint`. `supervise()` (what `swab up` does) restarts services that die.
    """

    def __init__(
        self, cfg: StackConfig, config_dir: str | Path, backend: Backend, log_dir: str | Path,
        endpoint: str | None = None, extra_args: dict[str, list[str]] | None = None,
        router: RouterMode | None = None,
    ) -> None:
        self.cfg = cfg
        self.config_dir = Path(config_dir)
        self.backend = backend
        self.log_dir = Path(log_dir)
        self.insecure = tls.insecure_requested(cfg.bus.insecure)
        self.endpoint = tls.endpoint_for(endpoint or cfg.stack.router_endpoint, self.insecure)
        self.router_mode: RouterMode = router or cfg.stack.router
        self.keys = Keys(cfg.bus.prefix)
        self.names = [s.name for s in cfg.stack.services if backend in s.backends]
        self.extra_args = extra_args or {}
        self.procs: dict[str, ServiceProcess] = {}
        self.router: zenoh.Session | None = None
        self.session: zenoh.Session | None = None
        self.alive: set[str] = set()
        # One condition for tokens, process exits and the supervisor; `stopping` is set under it.
        self.cv = threading.Condition()
        self.stopping = False
        self.supervisor: Supervisor | None = None
        self._token_sub: zenoh.Subscriber | None = None
        self._task_sub: zenoh.Subscriber | None = None
        self._task_state: TaskState | None = None
        self.audit: RouterAudit | None = None

    # The operator session's subscriptions hand their samples to channels, never to a Python callback: in
    # this process Zenoh's receive thread is the router's (real-time, shared by every session here), and a
    # callback would make it wait for the GIL, stalling all routing meanwhile.
    def _watch_tokens(self, handler: Any) -> None:
        """The token channel's reader (its own thread): token changes into `alive`, waking the condition."""
        while True:
            try:
                sample = handler.recv()  # releases the GIL while it waits
            except Exception:  # zenoh's ZError once the subscriber is undeclared: the channel is closed
                return
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            with self.cv:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.alive.add(name)
                else:
                    self.alive.discard(name)
                self.cv.notify_all()

    @property
    def task_state(self) -> TaskState | None:
        """The runner's latest state, decoded when asked (the status line, once a second), not per sample."""
        sub = self._task_sub
        sample = sub.try_recv() if sub is not None else None
        if sample is not None:
            with contextlib.suppress(CodecError):  # a bad sample keeps the last good state
                self._task_state = decode(sample.payload.to_bytes(), TaskState)
        return self._task_state

    def start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if self.router_mode == "embedded":
            if not self.insecure and self.audit is None:
                # Denials are silent to the sender: the router's audit logs them (services/common/zenoh_log.py).
                # At the router's priority: Zenoh's routing threads write into its pipe.
                with realtime.elevated("router"):
                    self.audit = RouterAudit().start()
            try:
                # The process's first Zenoh session: its runtime threads (all our traffic) at the router's
                # real-time priority, this process's Python threads at normal priority.
                with realtime.elevated("router"):
                    self.router = open_router(self.endpoint, self.cfg.stack.router_config, pki=self.cfg.bus.pki,
                                              insecure=self.insecure, prefix=self.cfg.bus.prefix,
                                              profile=self.backend)
            except Exception as exc:
                raise StackError(f"cannot start the embedded router on {self.endpoint}: {exc}") from exc
        try:
            # The stack watches the tokens and the runner's state as the operator's console does.
            self.session = open_session(BusConfig(prefix=self.cfg.bus.prefix, zenoh=self.cfg.bus.zenoh,
                                                  connect=[self.endpoint], pki=self.cfg.bus.pki,
                                                  insecure=self.insecure), "operator")
        except BusError as exc:
            raise StackError(f"cannot reach the {self.router_mode} router at {self.endpoint}: {exc}") from exc
        self._token_sub = self.session.liveliness().declare_subscriber(
            self.keys.alive("*"), zenoh.handlers.FifoChannel(TOKEN_CHANNEL), history=True)
        threading.Thread(target=self._watch_tokens, args=(self._token_sub.handler,), name="tokens",
                         daemon=True).start()
        # Only the latest state matters to the status line: a one-slot ring, read when the line is made.
        self._task_sub = self.session.declare_subscriber(self.keys.task_state, zenoh.handlers.RingChannel(1))
        for name in self.names:
            self.spawn(name)
        self._wait_all()

    def spawn(self, name: str, header: str | None = None) -> ServiceProcess:
        """Start (or, with a `header` for its log, restart) one service; its exit wakes the condition."""
        cfg_path = service_config_path(self.config_dir, name, self.backend)
        if not cfg_path.is_file():
            raise StackError(f"service {name}: config {cfg_path} does not exist")
        old = self.procs.get(name)
        if old is not None:
            old.wait_stopped()  # already dead: reaps it and closes its log handle
        sp = ServiceProcess(name, cfg_path, self.endpoint,
                            extra=["--prefix", self.cfg.bus.prefix, *security_args(self.cfg.bus.pki, self.insecure),
                                   *self.extra_args.get(name, [])],
                            log_dir=self.log_dir, append=header is not None, header=header)
        self.procs[name] = sp
        threading.Thread(target=self._reap, args=(sp,), name=f"reap-{name}", daemon=True).start()
        log.info("%s %s (pid %d, config %s)", "restarted" if header else "started", name, sp.proc.pid, cfg_path)
        return sp

    def _reap(self, sp: ServiceProcess) -> None:
        sp.proc.wait()
        with self.cv:
            self.cv.notify_all()

    def _wait_all(self) -> None:
        deadline = time.monotonic() + self.cfg.stack.start_timeout_s
        with self.cv:
            while True:
                dead = self.dead()
                if dead:
                    name = dead[0]
                    sp = self.procs[name]
                    raise StackError(f"service {name} exited with code {sp.proc.returncode} during start-up; "
                                     f"its log ({sp.log_path}) ends:\n{sp.tail(self.cfg.stack.log_tail_lines)}")
                missing = [n for n in self.names if n not in self.alive]
                if not missing:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise StackError(f"service(s) {', '.join(missing)} not alive within "
                                     f"{self.cfg.stack.start_timeout_s:.0f} s (logs in {self.log_dir})")
                self.cv.wait(min(left, 1.0))

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if not p.alive()]

    def supervise(self, on_failure: Callable[[str], None]) -> Supervisor:
        """Restart services that die (after `start()`); `on_failure(message)` once the restart limit is hit."""
        p = self.cfg.stack
        self.supervisor = Supervisor(
            self, RestartPolicy(p.restart_initial_s, p.restart_max_s, p.restart_limit, p.restart_window_s),
            on_failure, p.start_timeout_s, p.log_tail_lines)
        self.supervisor.start()
        return self.supervisor

    def status(self, name: str) -> str:
        if self.supervisor is not None:
            return self.supervisor.status(name)
        return "up" if name in self.alive else "DOWN"

    def stop(self) -> dict[str, int]:
        """Stop services in reverse start order, each with its own SIGTERM grace; returns each exit code.

        Safe to call twice. A slow or overrun shutdown is logged with the service's name (common.launch).
        """
        with self.cv:
            self.stopping = True
            self.cv.notify_all()
        if self.supervisor is not None:
            self.supervisor.join()
        codes: dict[str, int] = {}
        for name in reversed(list(self.procs)):
            codes[name] = self.procs[name].stop(self.cfg.stack.stop_timeout_s)
        for sub in (self._token_sub, self._task_sub):
            if sub is not None:
                sub.undeclare()  # closes its channel: the token reader ends
        self._token_sub = self._task_sub = None
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.router is not None:
            self.router.close()
            self.router = None
        if self.audit is not None:
            self.audit.stop()
            self.audit = None
        return codes

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
