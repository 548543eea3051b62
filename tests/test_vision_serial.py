"""The serial tool-head backend against the pty emulator: suction, force, refusals, silence, frozen sensors."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest

from services.common.clock import WallClock
from services.common.keys import Keys
from services.interfaces.toolhead import SuctionCmd
from services.vision.backends import BackendContext, SensorError, ToolReading, make_sensor
from services.vision.backends.serial import SerialToolSensor
from services.vision.config import SerialSensorConfig

from .toolhead_emulator import ToolheadEmulator


@pytest.fixture
def board() -> Iterator[ToolheadEmulator]:
    emu = ToolheadEmulator()
    try:
        yield emu
    finally:
        emu.close()


def sensor(port: str, **kw: object) -> SerialToolSensor:
    ctx = BackendContext(session=None, keys=Keys("swab"), clock=WallClock())  # type: ignore[arg-type]
    s = make_sensor(SerialSensorConfig(port=port, **kw), ctx)  # type: ignore[arg-type]
    assert isinstance(s, SerialToolSensor)
    return s


def read_until(s: SerialToolSensor, pred: Callable[[ToolReading], bool], timeout: float = 3.0) -> ToolReading:
    """Poll the board (each read is one blocking exchange) until a reading satisfies pred."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        r = s.read()
        if r is not None:
            last = r
            if pred(r):
                return r
    raise AssertionError(f"no matching reading within {timeout} s; last {last}")


def test_suction_cycle_and_force(board: ToolheadEmulator):
    s = sensor(board.port)
    s.connect()
    try:
        r = read_until(s, lambda r: True)
        assert abs(r.pressure_kpa) < 0.5 and not r.pump_on and not r.vent_open
        assert r.stamp_ns <= time.time_ns()
        board.sealed = True
        a = s.send(SuctionCmd.ON)
        assert (a.pump_on, a.vent_open) == (True, False)
        # The reply carries the board's measured state after the command, from the same exchange.
        assert a.reading is not None and a.reading.pump_on and abs(a.reading.pressure_kpa) < 1.0
        assert board.commands[-2:] == ["VENT", "PUMP"]  # vent closed before the pump starts
        r = read_until(s, lambda r: r.pressure_kpa <= -30.0)
        assert r.pump_on and not r.vent_open
        board.force_n = 1.25
        assert read_until(s, lambda r: r.force_n > 1.0).force_n == pytest.approx(1.25, abs=1e-3)
        a = s.send(SuctionCmd.VENT)
        assert (a.pump_on, a.vent_open) == (False, True)
        assert board.commands[-2:] == ["PUMP", "VENT"]
        read_until(s, lambda r: r.pressure_kpa > -1.0)
        a = s.send(SuctionCmd.OFF)
        assert (a.pump_on, a.vent_open) == (False, False)
        with pytest.raises(ValueError, match="not a valve command"):
            s.send("clear_fault")  # type: ignore[arg-type]  # only valve commands ever reach the board
    finally:
        s.disconnect()


def test_refused_command_is_an_error_naming_it(board: ToolheadEmulator):
    s = sensor(board.port)
    s.connect()
    try:
        board.refuse = "FAULT"
        with pytest.raises(SensorError, match="refused VENT: ERR FAULT"):
            s.send(SuctionCmd.ON)
    finally:
        s.disconnect()


def test_board_that_stops_answering_raises_after_max_failures():
    board = ToolheadEmulator(mode="silent", after=3)  # HELLO and two readings, then silence
    try:
        s = sensor(board.port, reply_timeout_s=0.02, max_failures=3)
        s.connect()
        assert read_until(s, lambda r: True) is not None
        results = []
        with pytest.raises(SensorError, match="stopped answering"):
            for _ in range(10):
                results.append(s.read())
        assert len(results) >= 2 and all(r is None for r in results[-2:])
        s.disconnect()
        with pytest.raises(SensorError, match="not reachable"):
            s.connect()  # HELLO gets no answer either
    finally:
        board.close()


def test_garbage_replies_are_never_readings():
    board = ToolheadEmulator(mode="garbage", after=1)
    try:
        s = sensor(board.port, reply_timeout_s=0.02, max_failures=2)
        s.connect()
        with pytest.raises(SensorError, match="answers garbage"):
            for _ in range(5):
                assert s.read() is None
    finally:
        board.close()


def test_frozen_sensor_gives_no_new_readings(board: ToolheadEmulator):
    s = sensor(board.port)
    s.connect()
    try:
        first = read_until(s, lambda r: True)
        board.frozen = True  # between two exchanges: no sample is taken after this
        stale = [s.read() for _ in range(20)]
        assert all(r is None for r in stale), stale
        board.frozen = False
        assert read_until(s, lambda r: True).stamp_ns > first.stamp_ns
    finally:
        s.disconnect()


def test_unreachable_port():
    s = sensor("/dev/does-not-exist")
    with pytest.raises(SensorError, match="not reachable"):
        s.connect()
