"""The serial stage backend against the emulated controller on a pty, and the platform service driving it."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path as FsPath

import pytest

from services.common import lineproto as lp
from services.common.bus import RequestError
from services.interfaces.platform import BaseCmd, BaseState, BaseStatus
from services.platform import protocol as sp
from services.platform.backends import Goto, Move, Path, Refused, Stop
from services.platform.backends.serial import SerialStageBackend
from services.platform.config import SerialBackendConfig, StationSpec

from .stage_emulator import StageEmulator
from .test_platform import Client, Watch

WDT_MS = 100


def config(port: str, **kw: object) -> SerialBackendConfig:
    base: dict[str, object] = dict(
        port=port, reply_timeout_s=0.05, max_failures=3, controller_watchdog_ms=WDT_MS, reconnect_interval_s=0.1,
        transfer_speed_mm_s=250.0, min_mm=[-200.0, -200.0, -100.0], max_mm=[200.0, 200.0, 700.0],
        stations=[StationSpec(name="home", position_mm=[0.0, 0.0, 0.0]),
                  StationSpec(name="patient", position_mm=[0.0, 0.0, 470.0], travel_mm=[100.0, 100.0, 150.0])],
    )
    base.update(kw)
    return SerialBackendConfig(**base)  # type: ignore[arg-type]


@pytest.fixture
def emu(tmp_path: FsPath) -> Iterator[StageEmulator]:
    e = StageEmulator(link=tmp_path / "stage")
    try:
        yield e
    finally:
        e.close()


def until(pred: Callable[[], bool], timeout: float = 3.0, every: Callable[[], object] | None = None) -> None:
    """Poll the backend (as the control loop does) until `pred` holds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if every is not None:
            every()
        if pred():
            return
        time.sleep(0.02)  # one control period between polls, like the service
    raise AssertionError("condition not reached")


def test_protocol_stage_state_lines():
    st = sp.StageState(sp.ENABLED | sp.MOVING, "0", (1, -2, 470000), (0, 0, 20000))
    line = lp.encode_line(5, "SS", *st.args())
    assert sp.parse_stage_state(lp.decode_line(line)) == st
    assert sp.StageState(0x10, "WDT", (0, 0, 0), (0, 0, 0)).fault_text().startswith("stage controller fault WDT")
    assert "axis z" in (sp.StageState(0x10, "LIM2", (0, 0, 0), (0, 0, 0)).fault_text() or "")
    for args in (("01", "0", 1, 2, 3), ("01", "0", 1, 2, 3, 0, 0, "x"), ("01", "0", 10**9, 0, 0, 0, 0, 0),
                 ("1FF", "0", 0, 0, 0, 0, 0, 0)):
        with pytest.raises(lp.ProtocolError):
            sp.parse_stage_state(lp.decode_line(lp.encode_line(1, "SS", *args)))


def test_goto_move_limits_stop_and_hold(emu):
    b = SerialStageBackend(config(emu.port))
    b.connect()
    try:
        assert emu.wdt_s == WDT_MS / 1000 and b.station == "home"
        r = b.read_state()
        assert r.connected and not r.enabled and r.fault is None
        with pytest.raises(Refused) as ei:
            b.send_command(Goto("patient"))
        assert ei.value.code == "disabled"
        b.enable()
        n = len(emu.commands)
        for cmd, code in ((Goto("kitchen"), "unknown_station"), (Move((0.0, 0.0, 160.0), 20.0), "out_of_range"),
                          (Move((300.0, 0.0, 0.0), 20.0), "out_of_range")):
            with pytest.raises(Refused) as ei:
                b.send_command(cmd)
            assert ei.value.code == code
        # The line protocol cannot blend a path: refused, never run as something else (docs/platform.md).
        with pytest.raises(Refused) as ei:
            b.send_command(Path((((0.0, 0.0, 10.0), 20.0), ((0.0, 0.0, 5.0), 8.0))))
        assert ei.value.code == "unsupported" and "consecutive moves" in str(ei.value)
        assert len(emu.commands) == n, "a refused command reached the controller"
        dur = b.send_command(Goto("patient"))
        assert dur == pytest.approx(470.0 / 250.0, rel=1e-3) and b.read_state().moving
        until(lambda: not b.read_state().moving, 5.0)
        r = b.read_state()
        assert r.station == "patient" and r.offset_mm == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)
        b.send_command(Move((0.0, 0.0, 100.0), 20.0))
        until(lambda: b.read_state().offset_mm[2] > 5.0)
        b.send_command(Stop())
        until(lambda: not b.read_state().moving, 1.0)
        r = b.read_state()
        assert 5.0 < r.offset_mm[2] < 100.0 and r.velocity_mm_s == [0.0, 0.0, 0.0] and r.fault is None
        b.estop()
        r = b.read_state()
        assert emu.estop and r.fault is None  # a latched e-stop is the service's status, not a fault
        with pytest.raises(Refused) as ei:
            b.send_command(Move((0.0, 0.0, 1.0), 20.0))
        assert ei.value.code == "estop"
        b.clear_fault()
        assert not emu.estop and not b.read_state().moving
    finally:
        b.disconnect()


def test_controller_stops_by_itself_when_the_host_is_silent(emu):
    b = SerialStageBackend(config(emu.port))
    b.connect()
    try:
        b.enable()
        b.send_command(Move((0.0, 0.0, 100.0), 20.0))
        assert b.read_state().moving and emu.moving()  # this cycle's read is the command's own reply
        # The host stops talking (a frozen service, a cut cable): the controller's own deadman.
        until(lambda: emu.stopped_at is not None, 2.0)
        assert emu.stopped_at is not None
        silent = emu.stopped_at - emu.last_cmd
        print(f"host silent -> controller stopped after {silent * 1e3:.1f} ms (WDT {WDT_MS} ms)")
        assert WDT_MS / 1000 < silent <= WDT_MS / 1000 + 0.02
        r = b.read_state()
        assert "WDT" in (r.fault or "") and "link timeout" in (r.fault or "")
        until(lambda: not b.read_state().moving, 1.0)
        with pytest.raises(Refused) as ei:
            b.send_command(Move((0.0, 0.0, 1.0), 20.0))
        assert ei.value.code == "fault"  # never resumes on its own
        b.clear_fault()
        assert b.read_state().fault is None and not emu.moving()
    finally:
        b.disconnect()


@pytest.mark.parametrize(("mode", "text"), [("silent", "stopped answering"), ("garbage", "answers garbage")])
def test_a_controller_that_stops_answering_or_answers_garbage_latches_a_fault(tmp_path, mode, text):
    e = StageEmulator(mode=mode, after=4)  # HELLO, WDT, EN and the GOTO are answered, then the mode applies
    b = SerialStageBackend(config(e.port))
    try:
        b.connect()
        b.enable()
        b.send_command(Move((0.0, 0.0, 50.0), 20.0))
        until(lambda: b.read_state().fault is not None, 3.0)
        r = b.read_state()
        assert text in (r.fault or "") and not r.connected
    finally:
        b.disconnect()
        e.close()


def test_unplugged_controller_latches_then_reconnects_and_holds(emu):
    b = SerialStageBackend(config(emu.port))
    b.connect()
    try:
        b.enable()
        b.send_command(Move((0.0, 0.0, 100.0), 20.0))
        emu.unplug()
        until(lambda: b.read_state().fault is not None, 2.0)
        assert "lost" in (b.read_state().fault or "") or "disconnected" in (b.read_state().fault or "")
        emu.replug()
        until(lambda: b.stats["reconnects"] >= 1, 3.0, every=b.read_state)
        r = b.read_state()
        assert r.fault is not None, "a reconnect must not clear the fault"
        b.clear_fault()
        r = b.read_state()
        assert r.fault is None and not r.moving  # the controller stopped on its own (WDT), and holds
    finally:
        b.disconnect()


# --- the platform service with the serial backend, over Zenoh -------------------------------------------
@pytest.mark.integration
def test_platform_service_on_the_serial_stage(start_service, session, keys, emu, tmp_path):
    cfg = tmp_path / "platform.toml"
    text = (FsPath(__file__).resolve().parents[1] / "configs/real/platform.toml").read_text()
    cfg.write_text(text.replace('port = "/dev/cruciswab-stage"', f'port = "{emu.port}"'))
    w = Watch(session, keys)
    c = Client(session, keys)
    try:
        plat = start_service("platform", cfg)
        st = w.wait(BaseState, lambda s: True)
        assert st.status is BaseStatus.DISABLED and st.backend == "serial" and st.connected
        with pytest.raises(RequestError) as ei:
            c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 1.0])
        assert ei.value.code == "disabled"
        c(BaseCmd.ENABLE)
        assert emu.enabled
        rep = c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 5.0], speed_mm_s=50.0, wait=True)
        assert rep.result == "arrived" and rep.offset_mm == pytest.approx([0.0, 0.0, 5.0], abs=1e-3)
        rep = c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 100.0], speed_mm_s=20.0)
        assert rep.result == "accepted"
        stop = c(BaseCmd.STOP)
        assert stop.result == "stopped" and not stop.moving and not emu.moving()  # replied at rest
        rep = c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 100.0], speed_mm_s=20.0)
        # The service is killed mid-move: the controller stops by itself after its watchdog.
        plat.kill()
        until(lambda: emu.stopped_at is not None, 2.0)
        assert emu.stopped_at is not None and emu.stopped_at - emu.last_cmd <= WDT_MS / 1000 + 0.02
    finally:
        c.close()
        w.close()
