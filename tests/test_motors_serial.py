"""The line protocol, and the serial backend against an emulated controller on a pty (normal, silent, garbage)."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.common.bus import RequestFailed
from services.common.clock import WallClock
from services.common.rate import RateTimer
from services.interfaces.motors import DoneReason, Enable, EventKind, Home, MotorStatus, Move
from services.motors import protocol as pr
from services.motors.backends.serial import SerialBackend
from services.motors.config import SerialBackendConfig, axes, load_config
from services.motors.controller import Controller
from services.robot_model import model as kin
from services.robot_model.robot import load_model

from .conftest import ROOT
from .latch_client import one_clear
from .motor_emulator import MotorEmulator

CFG = load_config(str(ROOT / "configs/motors.toml"))
MODEL = load_model(ROOT / "configs/robot.toml")
B = {"stamp_ns": 1, "seq": 0, "client": "t"}


# --- the protocol ---------------------------------------------------------------------------------------
def test_line_framing_and_checksum():
    line = pr.encode_line(42, "MOVE", 10000, "L", 0, 1, -2, 3)
    assert line.startswith(b"42 MOVE 10000 L 0 1 -2 3 *") and line.endswith(b"\n")
    assert pr.decode_line(line) == pr.Line(42, "MOVE", ("10000", "L", "0", "1", "-2", "3"))
    assert pr.decode_line(line.replace(b"\n", b"\r\n")).cmd == "MOVE"
    for bad, why in [
        (line.replace(b"MOVE", b"MOVF"), "checksum mismatch"),
        (line[:-6] + b"\n", "no checksum"),
        (b"\x00\xff\xfe garbage\n", "no checksum"),
        (b"x" * 300 + b"\n", "too long"),
        (b"", "no checksum"),
    ]:
        with pytest.raises(pr.ProtocolError, match=why):
            pr.decode_line(bad)
    with pytest.raises(ValueError):
        pr.encode_line(70000, "Q")
    with pytest.raises(ValueError):
        pr.encode_line(1, "BAD CMD")
    st8 = pr.ControllerState(pr.ENABLED | pr.HOMED, "DRV3", tuple(range(8)), tuple(range(-4, 4)))
    back = pr.parse_state(pr.decode_line(pr.encode_line(7, "ST", *st8.args())), 8)
    assert back == st8 and back.has(pr.HOMED) and not back.has(pr.MOVING)
    assert back.fault_text() == "controller fault DRV3: driver fault (overcurrent or overtemperature) on motor m4"


@given(st.integers(0, pr.SEQ_MOD - 1), st.lists(st.integers(-(2**31), 2**31 - 1), max_size=16),
       st.binary(min_size=1, max_size=8))
def test_any_single_byte_corruption_is_detected(seq, nums, junk):
    line = pr.encode_line(seq, "ST", "0B", "0", *nums)
    assert pr.decode_line(line).args[2:] == tuple(str(v) for v in nums)
    k = len(junk) % (len(line) - 1)
    corrupted = line[:k] + bytes([line[k] ^ (junk[0] | 1)]) + line[k + 1 :]
    with pytest.raises(pr.ProtocolError):
        pr.decode_line(corrupted)


# --- the backend against the emulator -------------------------------------------------------------------
@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[MotorEmulator]:
    emu = MotorEmulator(link=tmp_path / "ttyMOTORS")
    try:
        yield emu
    finally:
        emu.close()


def _backend(emu: MotorEmulator, timeout_s: float = 0.5) -> SerialBackend:
    # Generous reply timeouts: the emulator shares this process (and a loaded CI machine) with the test.
    # The controller watchdog is long for the same reason (a stalled test thread must not trip it).
    cfg = SerialBackendConfig(port=emu.port, reply_timeout_s=timeout_s, max_failures=3, reconnect_interval_s=0.1,
                              controller_watchdog_ms=3000)
    be = SerialBackend(cfg, axes(CFG.motors))
    be.connect()
    return be


class Loop:
    """The controller driven at 100 Hz on this thread, against the real-time emulator."""

    def __init__(self, be: SerialBackend) -> None:
        self.ctl = Controller(CFG.motors, axes(CFG.motors), be, WallClock())
        self.states: list = []
        self.timer = RateTimer(100.0, threading.Event())

    def cmd(self, c):
        return self.ctl.apply(self.ctl.prepare(c))

    def until(self, pred, cycles: int = 500):
        for _ in range(cycles):
            self.timer.wait()
            self.states.append(self.ctl.cycle(0, len(self.states)))
            if pred(self.states[-1]):
                return self.states[-1]
        raise AssertionError(f"not reached in {cycles} cycles: {self.states[-1]}")

    def ready(self) -> Loop:
        self.cmd(Enable(id="e", **B))
        self.cmd(Home(id="h", **B))
        self.until(lambda s: s.status is MotorStatus.IDLE and s.homed)
        return self


def _goal() -> list[float]:
    return [float(v) for v in kin.cable_lengths(MODEL, [0.3, -0.2, 0.4, 0.3])]


def test_serial_backend_moves_the_emulated_controller(emulator):
    be = _backend(emulator)
    assert be.fault is None and emulator.commands[:2] == ["HELLO", "WDT"]
    loop = Loop(be).ready()
    rep = loop.cmd(Move(id="m", target_mm=_goal(), duration_s=0.4, **B))
    loop.until(lambda s: s.status is MotorStatus.IDLE)
    done = [e for e in loop.ctl.events if e.kind is EventKind.DONE][-1]
    assert done.reason is DoneReason.COMPLETED
    loop.until(lambda s: not emulator.moving(), 5)  # its last one-period segment may still be ending
    pos, _ = emulator.state()
    assert [round(p) for p in pos] == rep.target_steps
    assert [m.position_steps for m in loop.states[-1].motors] == rep.target_steps
    assert all(s.fault is None for s in loop.states)
    # Within the controller's own rule: the limit plus one period of the commanded motion (this loop runs
    # in the test thread, which a loaded machine delays; see Controller.cycle / report.following_fault).
    mps = axes(CFG.motors)[0].mm_per_step
    for a, b in zip(loop.states, loop.states[1:], strict=False):
        for ma, mb in zip(a.motors, b.motors, strict=True):
            if ma.setpoint_steps is not None and mb.setpoint_steps is not None:
                slack = abs(mb.setpoint_steps - ma.setpoint_steps) * mps
                assert abs(mb.following_error_mm) <= CFG.motors.max_following_error_mm + slack + 1e-9
    # E-stop reaches the controller at once: nothing moves in the emulator from then on.
    loop.cmd(Move(id="m2", target_mm=[m.home_mm for m in CFG.motors.motors], duration_s=1.0, **B))
    loop.until(lambda s: emulator.moving())
    loop.ctl.estop(1, "test")
    assert not emulator.moving() and emulator.estop
    loop.until(lambda s: True, 5)
    assert loop.states[-1].status is MotorStatus.ESTOP and not emulator.moving()
    loop.ctl.clear_latch()
    assert not emulator.estop and loop.until(lambda s: True).status is MotorStatus.IDLE
    be.disconnect()


@pytest.mark.parametrize("mode", ["silent", "garbage"])
def test_a_controller_that_stops_answering_or_answers_garbage_ends_in_fault_not_motion(emulator, mode):
    be = _backend(emulator, 0.1)
    loop = Loop(be).ready()
    loop.cmd(Move(id="m", target_mm=_goal(), duration_s=2.0, **B))
    loop.until(lambda s: emulator.moving())
    emulator.mode, emulator.after = mode, emulator.answered  # from the next command on
    st = loop.until(lambda s: s.status is MotorStatus.FAULT, 20)
    assert st.fault is not None
    assert ("stopped answering" if mode == "silent" else "answers garbage") in st.fault
    assert not emulator.moving() and emulator.estop  # the ESTOP line still reached it
    assert [e.reason for e in loop.ctl.events if e.kind is EventKind.DONE] == [DoneReason.FAULT]
    k = loop.states.index(st)
    loop.until(lambda s: len(loop.states) >= k + 30, 60)
    assert all(s.status is MotorStatus.FAULT for s in loop.states[k:])
    assert all(m.velocity_mm_s == 0.0 for s in loop.states[k:] for m in s.motors)
    assert not emulator.moving()
    # Clearing needs a controller that answers again; it then stays put.
    with pytest.raises(RequestFailed, match=r"persists|fault"):
        loop.ctl.clear_latch()
    emulator.mode = "normal"
    loop.ctl.clear_latch()
    assert loop.until(lambda s: True).status is MotorStatus.IDLE and not emulator.moving()
    be.disconnect()


def test_unplugged_controller_faults_reconnects_and_never_moves_on_its_own(emulator):
    be = _backend(emulator, 0.2)
    loop = Loop(be).ready()
    here = [m.position_steps for m in loop.states[-1].motors]
    emulator.unplug()
    st = loop.until(lambda s: s.status is MotorStatus.FAULT, 50)
    assert st.fault and ("lost" in st.fault or "disconnected" in st.fault)
    emulator.replug()
    loop.until(lambda s: be.stats["reconnects"] >= 1, 100)
    loop.until(lambda s: True, 10)
    assert loop.states[-1].status is MotorStatus.FAULT  # latched until the operator's clear
    loop.ctl.clear_latch()
    st = loop.until(lambda s: True)
    assert st.status in (MotorStatus.IDLE, MotorStatus.DISABLED)
    assert [m.position_steps for m in st.motors] == here and not emulator.moving()
    np.testing.assert_array_equal([round(p) for p in emulator.state()[0]], here)
    be.disconnect()


def serial_config(tmp_path: Path, emu: MotorEmulator, reply_timeout_s: float = 0.3, wdt_ms: int = 3000) -> Path:
    """configs/motors.toml with the serial backend on the emulator (generous defaults: it runs in the test)."""
    text = (ROOT / "configs/motors.toml").read_text()
    head, _, _ = text.partition("[backend]")
    cfg = tmp_path / f"motors-serial-{wdt_ms}.toml"
    head = head.replace("deadman_s = 0.1", "deadman_s = 1.0")  # the clients are threads of this loaded process
    cfg.write_text(head.replace('robot = "configs/robot.toml"', f'robot = "{ROOT / "configs/robot.toml"}"')
                   + f'[backend]\ntype = "serial"\nport = "{emu.port}"\n'
                   + f"reply_timeout_s = {reply_timeout_s}\ncontroller_watchdog_ms = {wdt_ms}\n")
    return cfg


def wait_until(pred, timeout: float = 5.0, what: str = "condition"):
    """Poll a condition of the emulator (it has no events to wait on) until it holds."""
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"{what} not reached within {timeout} s"
        time.sleep(0.005)


@pytest.mark.integration
def test_the_service_runs_the_serial_backend_over_zenoh(start_service, session, keys, emulator, tmp_path):
    from .test_motors_service import Cmd, Watch, client

    start_service("motors", serial_config(tmp_path, emulator))
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "serial-tester")
    try:
        with client(session, keys, "serial-tester"):
            cmd(Enable)
            cmd(Home)
            w.event(lambda e: e.kind is EventKind.HOMED)
            rep = cmd(Move, target_mm=_goal(), duration_s=0.5)
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
            assert done.reason is DoneReason.COMPLETED
            assert [round(p) for p in emulator.state()[0]] == rep.target_steps
            # The controller goes quiet: the service reports a fault, and the controller is not moving.
            cmd(Move, target_mm=[m.home_mm for m in CFG.motors.motors], duration_s=2.0)
            w.state(lambda s: s.status is MotorStatus.MOVING and emulator.moving())
            emulator.mode, emulator.after = "silent", emulator.answered
            st = w.state(lambda s: s.status is MotorStatus.FAULT)
            assert st.fault is not None and "stopped answering" in st.fault
            assert all(m.velocity_mm_s == 0.0 for m in st.motors) and not emulator.moving()
    finally:
        w.close()


@pytest.mark.integration
def test_a_frozen_service_is_stopped_by_the_controllers_link_deadman(start_service, session, keys, emulator,
                                                                     tmp_path):
    """SIGSTOP the motors service mid-move: the controller stops its motors within its link timeout on its
    own and latches WDT; the service, resumed, reports the fault and holds until the operator's clear."""
    from .test_motors_service import Cmd, Watch, client

    wdt_s = 0.5  # above the host stalls this loaded test machine shows (docs/motor-protocol.md, Timing)
    sp = start_service("motors", serial_config(tmp_path, emulator, 0.05, int(wdt_s * 1000)))
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "frozen")
    try:
        with client(session, keys, "frozen"):
            cmd(Enable)
            cmd(Home)
            w.event(lambda e: e.kind is EventKind.HOMED)
            rep = cmd(Move, target_mm=_goal(), duration_s=3.0)
            wait_until(emulator.moving, what="the emulator moving")
            os.kill(sp.proc.pid, signal.SIGSTOP)
            try:
                wait_until(lambda: emulator.fault == "WDT", 5.0, "the controller's link deadman")
                with emulator.lock:
                    silence, last_cmd, fired = emulator.deadman_silence_s, emulator.last_cmd, emulator.deadman_at
                stopped = emulator.stopped_since()
                here = emulator.state()[0]
                assert stopped is not None and not emulator.moving()
                print(f"\nlink deadman: host silent {silence * 1e3:.1f} ms when it fired (limit {wdt_s * 1e3:.0f} ms);"
                      f" motors at rest {(stopped - last_cmd) * 1e3:.1f} ms after the host's last command")
                assert wdt_s <= silence <= wdt_s + 0.05
                assert fired is not None and stopped - last_cmd <= wdt_s
                wait_until(lambda: time.monotonic() > fired + 0.1, what="a while")
                assert emulator.state()[0] == here and not emulator.moving()  # nothing moves on its own
            finally:
                os.kill(sp.proc.pid, signal.SIGCONT)
            k = len(w.states)
            st = w.state(lambda s: s.status is MotorStatus.FAULT, after=k)
            assert st.fault is not None and "WDT" in st.fault, st.fault
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id)
            assert done.reason in (DoneReason.FAULT, DoneReason.DEADMAN)
            assert not emulator.moving()
            cmd.reject(Move, "fault", target_mm=_goal())
            k = len(w.states)
            cleared = one_clear(session, keys, "clr-wdt", "motors")
            assert cleared.ok and cleared.cleared and "WDT" in (cleared.latched_reason or "")
            assert cleared.status == "idle" and not cleared.moving  # held where it stopped
            w.state(lambda s: True, after=k + 20)
            assert not emulator.moving() and emulator.state()[0] == here
            # And it moves again when told to.
            back = cmd(Move, target_mm=[m.home_mm for m in CFG.motors.motors], duration_s=0.5)
            assert w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == back.id).reason is DoneReason.COMPLETED
    finally:
        w.close()


@pytest.mark.integration
def test_a_restarted_service_starts_disabled_and_holds(start_service, session, keys, emulator, tmp_path):
    """The service dies mid-move (SIGKILL): the controller's deadman stops the motors; a new service
    instance reports the latched fault, and after the operator's clear it is disabled (not moving) until
    `enable`."""
    from .test_motors_service import Cmd, Watch, client

    cfg = serial_config(tmp_path, emulator, 0.05, 500)
    sp = start_service("motors", cfg)
    w = Watch(session, keys)
    cmd = Cmd(session, keys, "restarter")
    try:
        with client(session, keys, "restarter"):
            cmd(Enable)
            cmd(Home)
            w.event(lambda e: e.kind is EventKind.HOMED)
            cmd(Move, target_mm=_goal(), duration_s=3.0)
            wait_until(emulator.moving, what="the emulator moving")
            sp.kill()
            wait_until(lambda: emulator.fault == "WDT", 5.0, "the controller's link deadman")
            assert not emulator.moving() and emulator.enabled  # stopped, still energised (holding)
            here = emulator.state()[0]
            k = len(w.states)
            start_service("motors", cfg)
            first = w.state(lambda s: True, after=k)
            assert first.status is MotorStatus.FAULT and first.fault and "WDT" in first.fault, first
            cmd.reject(Move, "fault", target_mm=_goal())
            cleared = one_clear(session, keys, "clr-restart", "motors")
            assert cleared.ok and cleared.cleared and cleared.status == "disabled" and not cleared.moving
            cmd.reject(Move, "disabled", target_mm=_goal())
            k = len(w.states)
            w.state(lambda s: True, after=k + 20)
            assert all(s.status is MotorStatus.DISABLED for s in w.states[k:])
            assert not emulator.moving() and emulator.state()[0] == here
            cmd(Enable)
            rep = cmd(Move, target_mm=[m.home_mm for m in CFG.motors.motors], duration_s=0.5)
            assert w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id).reason is DoneReason.COMPLETED
    finally:
        w.close()


def test_the_examples_in_the_protocol_doc_are_valid_lines():
    doc = (ROOT / "docs/motor-protocol.md").read_text().split("<!-- BEGIN Tool-head")[0]  # the motors part
    examples = [ln for ln in doc.splitlines() if ln[:1].isdigit() and " *" in ln]
    assert len(examples) >= 2
    for ln in examples:
        pr.decode_line(ln.encode("ascii"))
