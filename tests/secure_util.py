"""The secure stack for the security tests: a PKI in tmp, the router as its own process (mutual TLS, the ACL
generated from the topic registry, its audit), every service with its certificate, and clients under any role.

SWAB_INSECURE (set for the whole suite by conftest) must be unset before any of this runs.
"""

from __future__ import annotations

import os
import re
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import zenoh

from services.common import pki
from services.common.bus import BusConfig, open_session
from services.common.keys import Keys
from services.common.launch import RouterProcess
from services.common.messages import CodecError, decode
from services.common.tls import INSECURE_ENV
from services.interfaces.motors import MotorState
from services.interfaces.platform import BaseState
from services.interfaces.sim import WorldState
from services.interfaces.toolhead import Detections, ForceReading, SuctionState
from services.stack.config import load_stack
from services.stack.launcher import Stack

from .conftest import free_port
from .latch_client import clear, wait_released
from .stack_util import config_dir

KEYS = Keys("swab")
FORGED_SEQ = 1_000_000_000  # forged samples carry seq >= this, so a consumer can tell them apart
# `access denied: <role> may not <action> (<flow>) on <key>` (services/common/zenoh_log.py).
DENIED = re.compile(r"access denied: (\S+) may not (.+?) \((ingress|egress)\) on (\S+)")


def wait_for(pred: Any, timeout_s: float, what: str, every_s: float = 0.05) -> Any:
    """Poll `pred` (a log file, a database: no event to wait on) until it is truthy; AssertionError at the timeout."""
    deadline = time.monotonic() + timeout_s
    pause = threading.Event()
    while True:
        v = pred()
        if v or time.monotonic() > deadline:
            assert v, f"timed out after {timeout_s} s waiting for {what}"
            return v
        pause.wait(every_s)


class SecureStack:
    """A router process on a free TLS port and a `Stack` joining it; `client(role)` opens a session as `role`."""

    def __init__(self, tmp: Path, *overrides: dict[str, dict[str, Any]], services: list[str] | None = None,
                 extra: dict[str, list[str]] | None = None, profile: str = "sim") -> None:
        assert os.environ.get(INSECURE_ENV) != "1", "unset SWAB_INSECURE first (monkeypatch.delenv)"
        self.tmp = tmp
        self.pki = tmp / "pki"
        pki.init(self.pki)
        self.cfg = config_dir(tmp, {"stack.toml": {"bus": {"pki": str(self.pki)}}}, *overrides, services=services)
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.logs = tmp / "logs"
        self.router = RouterProcess(self.endpoint, self.logs, extra=["--pki", str(self.pki), "--profile", profile])
        self.stack: Stack | None = None
        self.sessions: list[zenoh.Session] = []
        try:
            self.router.wait_ready()
            self.stack = Stack(load_stack(self.cfg), self.cfg, profile, self.logs, self.endpoint,  # type: ignore[arg-type]
                               extra, router="external")
            self.stack.start()
        except BaseException:
            self.stop()
            raise

    def client(self, role: str) -> zenoh.Session:
        """A session with a valid certificate as `role` (closed by `stop`)."""
        s = open_session(BusConfig(connect=[self.endpoint], pki=str(self.pki)), role)
        self.sessions.append(s)
        return s

    def router_log(self) -> str:
        return self.router.output()

    def denials(self) -> set[tuple[str, str, str, str]]:
        """Every (role, action, flow, key) the router's audit logged as denied so far (each once)."""
        return {m.groups() for m in DENIED.finditer(self.router_log())}  # type: ignore[misc]

    def wait_denied(self, expected: set[tuple[str, str, str, str]], timeout_s: float = 10.0) -> None:
        """Until the router's log names every expected denial."""
        wait_for(lambda: expected <= self.denials(), timeout_s,
                 f"the router to log the denials {sorted(expected - self.denials())}")

    def stop(self) -> dict[str, int]:
        for s in self.sessions:
            s.close()
        self.sessions.clear()
        codes = self.stack.stop() if self.stack is not None else {}
        codes["router"] = self.router.stop()
        return codes


OBSERVED: dict[str, type] = {KEYS.motors_state: MotorState, KEYS.base_state: BaseState, KEYS.sim_world: WorldState,
                             KEYS.tool_force: ForceReading, KEYS.tool_detections: Detections,
                             KEYS.tool_suction_state: SuctionState}


class Observer:
    """The newest sample of each key and every forged one seen, as a legitimate consumer (the monitor) gets them."""

    TYPES = OBSERVED

    def __init__(self, session: zenoh.Session) -> None:
        self.last: dict[str, Any] = {}
        self.count: dict[str, int] = dict.fromkeys(self.TYPES, 0)
        self.forged: list[tuple[str, Any]] = []
        self.cv = threading.Condition()
        self.subs = [session.declare_subscriber(k, self._on) for k in self.TYPES]

    def _on(self, s: zenoh.Sample) -> None:
        k = str(s.key_expr)
        try:
            msg = decode(s.payload.to_bytes(), self.TYPES[k])
        except CodecError as exc:
            msg = exc  # a forgery needs no valid encoding to be one
        with self.cv:
            if isinstance(msg, CodecError) or msg.seq >= FORGED_SEQ:
                self.forged.append((k, msg))
            else:
                self.last[k] = msg
                self.count[k] += 1
            self.cv.notify_all()

    def fresh(self, key: str, timeout_s: float = 5.0) -> Any:
        """The first sample of `key` that arrives from now on."""
        with self.cv:
            n = self.count[key]
            assert self.cv.wait_for(lambda: self.count[key] > n, timeout_s), f"no sample on {key}"
            return self.last[key]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def operator_clear(op: zenoh.Session, keys: Keys, rx_ns: int, why: str) -> None:
    """The operator's clear, answered cleared by all three devices. A clear sooner than RELEASE_S after the
    e-stop's arrival is refused "e-stop still asserted (last sample N ms ago)" (a hold-off of the contract,
    services/common/latch.py): wait it out, and once more for a device that got the sample later."""
    cleared: set[str] = set()
    wait_released(rx_ns, margin_s=0.05)
    for _ in range(5):
        ok, errors = clear(op, keys, f"op-{uuid.uuid4().hex[:8]}", reason=why)
        assert not errors and sorted(ok) == ["motors", "platform", "vision"], (ok, errors)
        cleared |= {d for d, r in ok.items() if r.cleared}
        held = [r for r in ok.values() if not r.ok]
        if not held:
            break
        m = re.search(r"still asserted \(last sample (\d+) ms ago\)", held[0].message)
        assert m is not None, [(r.device, r.status, r.message) for r in held]
        wait_released(time.time_ns() - int(m.group(1)) * 1_000_000, margin_s=0.05)
    assert cleared == {"motors", "platform", "vision"}, (why, cleared)
