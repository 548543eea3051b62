"""The suction cup in the safety chain: the tool head as a process over Zenoh, on the emulated serial board.

E-stop while holding, restart, unplug/replug and power cycle of the board, client tokens and heartbeats,
bad commands: the pump never changes unless a valid, permitted command says so.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar

import pytest
import zenoh

from services.common.bus import RequestError, request
from services.common.keys import Keys
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.safety import EStop
from services.interfaces.toolhead import SuctionCmd, SuctionCommand, SuctionReply, SuctionState, ToolStatus

from .clients import Heartbeats
from .conftest import ROOT
from .latch_client import assert_bad_clears_refused, old_clear_fault, one_clear, wait_released
from .toolhead_emulator import ToolheadEmulator

pytestmark = pytest.mark.integration
T = TypeVar("T")
CLIENT = "task"


class Latest(Generic[T]):
    """Decoded samples of one key; wait() blocks until a predicate holds for the newest one."""

    def __init__(self, session: zenoh.Session, key: str, typ: type[T]) -> None:
        self.cv = threading.Condition()
        self.items: list[T] = []
        self.count = 0
        self.typ = typ
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        item = decode(s.payload.to_bytes(), self.typ)
        with self.cv:
            self.items.append(item)
            self.count += 1
            del self.items[:-200]
            self.cv.notify_all()

    def wait(self, pred: Callable[[T], bool], timeout: float, what: str, after: int = 0) -> T:
        """The newest item once `pred` holds for it and more than `after` items have arrived in all."""
        with self.cv:
            ok = self.cv.wait_for(lambda: self.count > after and bool(self.items) and pred(self.items[-1]),
                                  timeout=timeout)
            assert ok, f"timed out waiting for {what}; last: {self.items[-1] if self.items else None}"
            return self.items[-1]

    def since(self, count: int) -> list[T]:
        with self.cv:
            n = self.count - count
            return list(self.items[-n:]) if n > 0 else []

    def close(self) -> None:
        self.sub.undeclare()


def suction(session: zenoh.Session, keys: Keys, rid: str, cmd: SuctionCmd, client: str = CLIENT) -> SuctionReply:
    return request(session, keys.tool_suction_cmd, SuctionCommand(id=rid, stamp_ns=time.time_ns(), seq=0, cmd=cmd,
                                                                  client=client), SuctionReply, timeout_s=5.0)


def refused(session: zenoh.Session, keys: Keys, rid: str, cmd: SuctionCmd, client: str = CLIENT) -> RequestError:
    with pytest.raises(RequestError) as ei:
        suction(session, keys, rid, cmd, client)
    assert ei.value.rid == rid
    return ei.value


def raw_error(session: zenoh.Session, key: str, payload: bytes) -> ErrorReply:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None, replies
    return decode(replies[0].err.payload.to_bytes(), ErrorReply)


def vision_config(tmp: Path, port: str) -> Path:
    """configs/vision.toml with the serial board on `port` (the sim camera sees nothing: no simulator)."""
    text = (ROOT / "configs/vision.toml").read_text()
    head = text.split("[vision.sensor]", 1)[0]
    cfg = tmp / "vision.toml"
    cfg.write_text(head + f'[vision.sensor]\ntype = "serial"\nport = "{port}"\nreply_timeout_s = 0.05\n'
                   'max_failures = 2\n')
    return cfg


@pytest.fixture
def head(tmp_path: Path, session: zenoh.Session, keys: Keys) -> Iterator[dict[str, Any]]:
    board = ToolheadEmulator(link=tmp_path / "toolhead")
    subs = {"state": Latest(session, keys.tool_suction_state, SuctionState),
            "status": Latest(session, keys.tool_status, ToolStatus)}
    try:
        yield {"board": board, "cfg": vision_config(tmp_path, board.port), **subs}
    finally:
        for s in subs.values():
            s.close()
        board.close()


def test_estop_while_holding_keeps_the_seal_and_latches(head, start_service, session, keys):
    board, state, status = head["board"], head["state"], head["status"]
    token = session.liveliness().declare_token(keys.alive(CLIENT))
    beats = Heartbeats(session, keys, CLIENT, token=False)
    try:
        start_service("vision", head["cfg"])
        state.wait(lambda s: not s.pump_on and not s.vent_open, 10.0, "the board's first state")
        board.sealed = True
        rep = suction(session, keys, "on-1", SuctionCmd.ON)
        assert rep.pump_on and not rep.vent_open and not rep.estop and rep.measured_stamp_ns is not None
        state.wait(lambda s: s.sealed, 5.0, "sealed")
        sent = len(board.valve_commands())

        session.put(keys.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=0, source="test", reason="drill")))
        st = state.wait(lambda s: s.estop, 2.0, "the e-stop latch in the suction state")
        latched_ns = st.stamp_ns  # the e-stop arrived before this state was stamped
        assert st.sealed and st.pump_on and not st.vent_open
        s = status.wait(lambda s: s.estop, 2.0, "the e-stop latch in the tool status")
        assert 'e-stop by test: "drill"' in (s.fault or ""), s.fault
        for cmd in (SuctionCmd.VENT, SuctionCmd.OFF, SuctionCmd.ON):
            e = refused(session, keys, f"r-{cmd.value}", cmd)
            assert e.code == "estop" and "operator's clear" in e.message
        # Still holding a second later: every state sealed, the pump on, nothing sent to the board.
        n = state.count
        state.wait(lambda s: True, 5.0, "more states", after=n + 40)
        assert all(x.sealed and x.pump_on and x.estop for x in state.since(n))
        assert len(board.valve_commands()) == sent and board.pump and not board.vent

        # An old client's clear_fault on the command key, and bad clears: refused, naming the field; still latched.
        e2 = raw_error(session, keys.tool_suction_cmd, old_clear_fault("old-1"))
        assert e2.id == "old-1" and e2.error.code == "invalid_message", e2
        assert "clear_fault" in e2.error.message and "$.cmd" in e2.error.message, e2
        assert_bad_clears_refused(session, keys)
        n = state.count
        state.wait(lambda s: True, 5.0, "more states", after=n + 3)
        assert all(x.estop for x in state.since(n))
        assert refused(session, keys, "v-1", SuctionCmd.VENT).code == "estop"

        # The operator's clear: the board's measured state, the valves untouched.
        wait_released(latched_ns)  # one e-stop sample: released once RELEASE_S has passed without another
        rep = one_clear(session, keys, "clr-1", "vision", reason="drill over")
        assert rep.ok and rep.cleared and rep.status == "ok" and not rep.moving
        assert rep.latched_reason is not None and 'e-stop by test: "drill"' in rep.latched_reason
        assert rep.pump_on and rep.vent_open is False and rep.sealed and rep.measured_ns is not None
        assert rep.pressure_kpa is not None and rep.pressure_kpa < -10.0
        assert len(board.valve_commands()) == sent, "a clear must not touch the valves"
        state.wait(lambda s: not s.estop and s.sealed, 2.0, "the latch released, still sealed")
        again = one_clear(session, keys, "clr-1b", "vision")
        assert again.ok and not again.cleared and again.latched_reason is None
        # Any sample on the key is an e-stop, even one that does not decode.
        session.put(keys.safety_estop, b"\xff not an EStop")
        again_st = state.wait(lambda s: s.estop, 2.0, "latched again by an undecodable e-stop")
        assert refused(session, keys, "v-2", SuctionCmd.VENT).code == "estop"
        wait_released(again_st.stamp_ns)
        assert one_clear(session, keys, "clr-2", "vision").cleared
        rep = suction(session, keys, "v-3", SuctionCmd.VENT)
        assert rep.vent_open and not rep.pump_on and not rep.estop
        state.wait(lambda s: not s.sealed and s.pressure_kpa > -3.0, 5.0, "vented")
    finally:
        beats.close()
        token.undeclare()


def test_restart_unplug_and_power_cycle_send_nothing(head, start_service, session, keys):
    board, state, status = head["board"], head["state"], head["status"]
    token = session.liveliness().declare_token(keys.alive(CLIENT))
    try:
        sp = start_service("vision", head["cfg"])
        st = state.wait(lambda s: True, 10.0, "the board's first state")
        assert not st.pump_on and not st.vent_open  # the board's power-up state, as read
        assert board.valve_commands() == [], "the tool head sent a valve command at start"
        board.sealed = True
        suction(session, keys, "on-1", SuctionCmd.ON)
        state.wait(lambda s: s.sealed, 5.0, "sealed")

        # The service restarts while holding: it reads the board and sends nothing.
        mark = len(board.commands)
        assert sp.stop() == 0
        n = state.count
        start_service("vision", head["cfg"])
        # A clear the moment the token appears is answered with the board's state, never refused.
        rep = one_clear(session, keys, "clr-0", "vision")
        assert rep.ok and not rep.cleared and rep.pump_on and rep.vent_open is False and rep.measured_ns is not None
        st = state.wait(lambda s: True, 10.0, "a state from the restarted service", after=n)
        assert st.pump_on and st.sealed and board.valve_commands(mark) == []
        assert "HELLO" in board.commands[mark:]

        # The cable is pulled while the board stays powered: a fault, then a reconnect that re-sends nothing.
        board.unplug()
        status.wait(lambda s: "tool-head board" in (s.fault or ""), 5.0, "a sensor fault")
        assert refused(session, keys, "on-2", SuctionCmd.ON).code == "sensor_fault"
        mark = len(board.commands)
        board.replug()
        n = state.count
        st = state.wait(lambda s: True, 10.0, "a state after the replug", after=n)
        assert st.pump_on and st.sealed and board.pump, "the board kept pumping while unplugged"
        assert board.valve_commands(mark) == [] and "HELLO" in board.commands[mark:]

        # The board itself restarts (pump off): the tool head reports it and never turns the pump back on.
        board.unplug()
        status.wait(lambda s: "tool-head board" in (s.fault or ""), 5.0, "a sensor fault")
        board.power_cycle()
        mark = len(board.commands)
        board.replug()
        n = state.count
        st = state.wait(lambda s: True, 10.0, "a state after the power cycle", after=n)
        assert not st.pump_on and not st.vent_open
        n = state.count
        state.wait(lambda s: True, 5.0, "more states", after=n + 25)
        assert not any(x.pump_on for x in state.since(n)) and board.valve_commands(mark) == []
    finally:
        token.undeclare()


BAD = [
    (b"{not json", "malformed", None),
    (b"", "malformed", None),
    (b'{"id":"b1","stamp_ns":1,"seq":0,"cmd":"suck","client":"task"}', "invalid_message", "$.cmd"),
    (b'{"id":"b2","stamp_ns":1,"seq":0,"cmd":"on"}', "invalid_message", "client"),
    (b'{"id":"b3","stamp_ns":1,"seq":0,"cmd":"on","client":"bad name!"}', "invalid_message", "$.client"),
    (b'{"id":"b4","stamp_ns":NaN,"seq":0,"cmd":"on","client":"task"}', "malformed", None),
    (b'{"id":"b5","stamp_ns":1e400,"seq":0,"cmd":"on","client":"task"}', "invalid_message", "$.stamp_ns"),
    (b'{"id":"b6","stamp_ns":-1,"seq":0,"cmd":"vent","client":"task"}', "invalid_message", "$.stamp_ns"),
    (b'{"id":"b7","stamp_ns":1,"seq":0,"cmd":"on","client":"task","pump":true}', "invalid_message", "pump"),
    (b'{"id":"' + b"x" * 300 + b'","stamp_ns":1,"seq":0,"cmd":"on","client":"task"}', "invalid_message", "$.id"),
    (b'{"id":"b9","stamp_ns":1,"seq":0,"cmd":"on","client":"task","pad":"' + b"y" * 1_000_000 + b'"}',
     "too_large", "1000"),
]


def test_bad_and_unpermitted_commands_change_nothing(head, start_service, session, keys):
    board, state = head["board"], head["state"]
    sp = start_service("vision", head["cfg"])
    state.wait(lambda s: True, 10.0, "the board's first state")
    # No liveliness token for the client: on and vent are refused, off (pump off, vent closed) is not.
    for cmd in (SuctionCmd.ON, SuctionCmd.VENT):
        e = refused(session, keys, f"nc-{cmd.value}", cmd)
        assert e.code == "no_client" and "alive/task" in e.message
    assert board.valve_commands() == []
    assert not suction(session, keys, "off-1", SuctionCmd.OFF).pump_on
    sent = len(board.valve_commands())
    for payload, code, named in BAD:
        e = raw_error(session, keys.tool_suction_cmd, payload)
        assert e.error.code == code, (payload[:80], e)
        if named is not None:
            assert named in e.error.message, (payload[:80], e.error.message)
    assert len(board.valve_commands()) == sent and not board.pump and not board.vent
    # The loop is still serving, and a permitted command works.
    token = session.liveliness().declare_token(keys.alive(CLIENT))
    try:
        assert suction(session, keys, "on-1", SuctionCmd.ON).pump_on
    finally:
        token.undeclare()
    assert sp.alive() and "Traceback" not in sp.output()


def test_silent_client_is_reported_and_the_cup_keeps_holding(head, start_service, session, keys):
    board, state, status = head["board"], head["state"], head["status"]
    token = session.liveliness().declare_token(keys.alive(CLIENT))
    beats = Heartbeats(session, keys, CLIENT, token=False)
    try:
        start_service("vision", head["cfg"])
        state.wait(lambda s: True, 10.0, "the board's first state")
        board.sealed = True
        suction(session, keys, "on-1", SuctionCmd.ON)
        status.wait(lambda s: s.client == CLIENT and s.deadman is None, 5.0, "the commanding client, beating")
        sent = len(board.valve_commands())
        beats.close()
        s = status.wait(lambda s: "no heartbeat" in (s.deadman or ""), 5.0, "the deadman report")
        assert s.client == CLIENT and not s.estop
        token.undeclare()
        status.wait(lambda s: "liveliness token disappeared" in (s.deadman or ""), 5.0, "the lost token")
        n = state.count
        state.wait(lambda s: True, 5.0, "more states", after=n + 25)
        assert all(x.pump_on and x.sealed for x in state.since(n)), "silence must not change the pump"
        assert len(board.valve_commands()) == sent
        assert refused(session, keys, "v-1", SuctionCmd.VENT).code == "no_client"
        # The client comes back: the report clears by itself.
        token = session.liveliness().declare_token(keys.alive(CLIENT))
        beats = Heartbeats(session, keys, CLIENT, token=False)
        status.wait(lambda s: s.deadman is None, 5.0, "the client back")
    finally:
        beats.close()
        with contextlib.suppress(zenoh.ZError):
            token.undeclare()
