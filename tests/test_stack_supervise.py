"""`swab up` supervision: a killed service comes back disabled and nothing moves; too many deaths stop the stack."""

from __future__ import annotations

import json
import os
import queue
import signal
import threading
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common.bus import zenoh_config
from services.common.keys import Keys
from services.common.messages import decode
from services.interfaces.motors import MotorState, MotorStatus
from services.interfaces.task import TaskStateName
from services.stack.config import load_stack
from services.stack.supervise import RestartPolicy

from .conftest import ROOT, free_port
from .stack_util import Watch, config_dir, start_run, up
from .test_stack_up import _gone, _pids, _Reader, _up, _wait_gone

pytestmark = pytest.mark.integration

# Commands that energise or move an actuator: none may follow a restart unless an operator asks.
MOTION = {"enable", "home", "move", "trajectory"}
PROBE = b'{"probe": "spy"}'


class _Bus:
    """A client on the stack's router watching what the supervision test needs, all by callbacks (no polling):
    the motors' token, their states, and every query anyone sends to `motors/cmd` (a never-replying spy
    queryable, as the recorder does)."""

    def __init__(self, ep: str, keys: Keys) -> None:
        self.session = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[ep]))
        self.cv = threading.Condition()
        self.tokens: queue.Queue[zenoh.SampleKind] = queue.Queue()
        self.states: list[MotorState] = []
        self.cmds: list[Any] = []
        s = self.session
        self._ents = [
            s.liveliness().declare_subscriber(keys.alive("motors"), lambda t: self.tokens.put(t.kind),
                                              history=True),
            s.declare_subscriber(keys.motors_state, self._on_state),
            s.declare_queryable(keys.motors_cmd, self._on_cmd, complete=False),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        st = decode(sample.payload.to_bytes(), MotorState)
        with self.cv:
            self.states.append(st)
            self.cv.notify_all()

    def _on_cmd(self, q: zenoh.Query) -> None:
        try:
            raw = q.payload.to_bytes() if q.payload is not None else b""
            with self.cv:
                self.cmds.append(raw if raw == PROBE else json.loads(raw))
                self.cv.notify_all()
        finally:
            q.drop()

    def wait(self, pred: Any, timeout_s: float, what: str) -> None:
        with self.cv:
            assert self.cv.wait_for(pred, timeout_s), f"timed out after {timeout_s} s waiting for {what}"

    def arm_spy(self, ep: str, keys: Keys) -> None:
        """Prove the spy sees other clients' queries: a probe from a second session must reach it."""
        other = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[ep]))
        try:
            for _ in other.get(keys.motors_cmd, payload=PROBE, timeout=2.0):
                pass
        finally:
            other.close()
        self.wait(lambda: PROBE in self.cmds, 10, "the spy to see a probe query")

    def motion(self) -> list[Any]:
        with self.cv:
            return [c for c in self.cmds if isinstance(c, dict) and c.get("cmd") in MOTION]

    def close(self) -> None:
        for e in reversed(self._ents):
            e.undeclare()
        self.session.close()


def _token(bus: _Bus, kind: zenoh.SampleKind, timeout_s: float) -> None:
    while True:
        got = bus.tokens.get(timeout=timeout_s)  # queue.Empty fails the test
        if got == kind:
            return


def _assert_parked(states: list[MotorState]) -> None:
    for s in states:
        assert s.status == MotorStatus.DISABLED and not s.enabled, (s.status, s.enabled, s.seq)
        assert all(m.velocity_mm_s == 0.0 for m in s.motors), s
        assert s.active_cmd_id is None and s.active_client is None, s


def test_killed_motors_restart_disabled_and_nothing_moves(tmp_path: Path):
    keys = Keys("swab")
    ep = f"tcp/127.0.0.1:{free_port()}"
    up = _up(config_dir(tmp_path, services=["kinematics", "motors", "task"]), ep, tmp_path)
    out = _Reader(up, "stack up on")
    out.start()
    bus = None
    try:
        assert out.seen.wait(60), out.text()
        bus = _Bus(ep, keys)
        bus.arm_spy(ep, keys)
        (m,) = out.wait(r"started motors \(pid (\d+)", 5)
        old_pid = int(m.group(1))
        _token(bus, zenoh.SampleKind.PUT, 10)  # history: the running motors' token
        os.kill(old_pid, signal.SIGKILL)
        _token(bus, zenoh.SampleKind.DELETE, 10)
        with bus.cv:
            first_new = len(bus.states)  # the dead process published nothing after its token went
        _token(bus, zenoh.SampleKind.PUT, 60)
        (m,) = out.wait(r"restarted motors \(pid (\d+)", 5)
        assert int(m.group(1)) != old_pid and not _gone(int(m.group(1)))
        # The restarted service's first states: disabled, not enabled, nothing moving, nobody commanding.
        bus.wait(lambda: len(bus.states) >= first_new + 20, 30, "20 states of the restarted motors")
        _assert_parked(bus.states[first_new:first_new + 20])
        assert bus.motion() == [], f"motion commands after the restart: {bus.motion()}"
        # The restart and its cause are logged and shown in the status line.
        out.wait(rf"service motors \(pid {old_pid}\) killed by SIGKILL after .* restarting it in 0\.5 s", 5)
        out.wait(r"motors:up \(1 restart, last killed by SIGKILL\)", 10)
        assert up.poll() is None, "swab up stopped instead of restarting the service"
    finally:
        if bus is not None:
            bus.close()
        up.send_signal(signal.SIGTERM)
        up.wait(60)
        out.join(10)
    text = out.text()
    assert up.returncode == 0, text
    assert not _wait_gone(_pids(text), 10.0), f"processes left behind:\n{text}"


def test_motors_killed_mid_run_restart_disabled_and_the_runner_stays_in_fault(tmp_path: Path):
    keys = Keys("swab")
    ep = f"tcp/127.0.0.1:{free_port()}"
    # The whole simulated stack but the monitor (whatever services stack.toml lists).
    names = [n for n in load_stack(ROOT / "configs").stack.services if "sim" in n.backends and n.name != "monitor"]
    st = up(config_dir(tmp_path, services=[n.name for n in names]), ep, tmp_path / "logs")
    failed: list[str] = []
    st.supervise(failed.append)
    bus = _Bus(ep, keys)
    watch = Watch(bus.session, keys)
    try:
        bus.arm_spy(ep, keys)
        _token(bus, zenoh.SampleKind.PUT, 10)
        start_run(bus.session, keys)
        # Past preflight the runner supervises the required services' tokens.
        watch.wait(lambda: watch.reached(TaskStateName.PICK_SWAB) or watch.reached(TaskStateName.FAULT), 90,
                   "the run to leave preflight")
        assert not watch.reached(TaskStateName.FAULT), f"the run faulted before the kill: {watch.last_error()}"
        os.kill(st.procs["motors"].proc.pid, signal.SIGKILL)
        _token(bus, zenoh.SampleKind.DELETE, 10)
        with bus.cv:
            first_new, n_cmds = len(bus.states), len(bus.cmds)
        watch.wait(lambda: watch.reached(TaskStateName.FAULT), 30, "the runner to fault on the lost motors")
        _token(bus, zenoh.SampleKind.PUT, 60)
        bus.wait(lambda: len(bus.states) >= first_new + 20, 30, "20 states of the restarted motors")
        for s in bus.states[first_new:first_new + 20]:
            # Disabled, or latched by the runner's e-stop escalation: either way not energised, not moving.
            assert s.status in (MotorStatus.DISABLED, MotorStatus.ESTOP) and not s.enabled, (s.status, s.seq)
            assert all(m.velocity_mm_s == 0.0 for m in s.motors) and s.active_cmd_id is None, s
        with bus.cv:
            after = [c for c in bus.cmds[n_cmds:] if isinstance(c, dict)]
        assert not [c for c in after if c.get("cmd") in MOTION], f"motion commands after the kill: {after}"
        # The runner stays in fault with the motors back: two more of its periodic states say so.
        n = len(watch.states)
        watch.wait(lambda: len(watch.states) >= n + 2, 10, "two more task states")
        # (The reason is the runner's: the lost token, or the stop nobody acknowledged and its e-stop.)
        assert all(t.state == TaskStateName.FAULT and t.last_error for t in watch.states[n:]), watch.states[n:]
        assert st.status("motors") == "up (1 restart, last killed by SIGKILL)" and not failed
        assert not bus.states[-1].enabled
    finally:
        watch.close()
        bus.close()
        codes = st.stop()
    assert all(c == 0 for c in codes.values()), (codes, {n: p.output()[-2000:] for n, p in st.procs.items()})


def test_too_many_deaths_stop_the_stack_naming_the_service(tmp_path: Path):
    fast = {"stack.toml": {"stack": {"restart_limit": 2, "restart_initial_s": 0.05, "restart_max_s": 0.1}}}
    ep = f"tcp/127.0.0.1:{free_port()}"
    up = _up(config_dir(tmp_path, fast, services=["kinematics"]), ep, tmp_path)
    out = _Reader(up, "stack up on")
    out.start()
    try:
        assert out.seen.wait(60), out.text()
        for n in range(3):  # two restarts allowed, the third death ends the stack
            m = out.wait(r"(?:re)?started kinematics \(pid (\d+)", 60, count=n + 1)[n]
            os.kill(int(m.group(1)), signal.SIGKILL)
        up.wait(60)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)
        out.join(10)
    text = out.text()
    assert up.returncode == 1, text
    assert "kinematics" in text and "with 2 restart(s) within the last 60 s (limit 2): giving up" in text, text
    # The message quotes the service's last log lines: the restart markers the stack wrote into it.
    assert "--- swab up: restart 2 of kinematics (it was killed by SIGKILL) ---" in text, text
    assert "stack stopped" in text
    assert not _wait_gone(_pids(text), 10.0)


def test_back_off_doubles_up_to_its_cap():
    p = RestartPolicy(initial_s=0.5, max_s=8.0, limit=5, window_s=60.0)
    assert [p.delay_s(n) for n in range(1, 8)] == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 8.0]
