"""The platform (base stage) service as a process over Zenoh, driving the simulator's stage over its link."""

from __future__ import annotations

import itertools
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import zenoh

from services.common.bus import RequestError, request, wait_alive, zenoh_config
from services.common.keys import Keys
from services.common.launch import ServiceProcess, open_router
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.platform import (
    BaseCmd,
    BaseEvent,
    BaseEventKind,
    BaseReply,
    BaseRequest,
    BaseState,
    BaseStatus,
    DoneReason,
)
from services.interfaces.safety import EStop, Heartbeat
from services.interfaces.sim import WorldState
from services.sim.config import load_config as load_sim_config
from services.sim.stage_motion import stop_time_s

from .conftest import ROOT, free_port
from .latch_client import assert_bad_clears_refused, old_clear_fault, one_clear, wait_released

pytestmark = pytest.mark.integration

PERIOD_S = 1 / 50.0  # configs/platform.toml rate_hz
DEADMAN_S = 0.1
LINK_TIMEOUT_S = 0.1  # configs/sim.toml [sim.stage].link_timeout_s
SIM_STAGE = load_sim_config(str(ROOT / "configs/sim.toml")).sim.stage
STOP_20_S = stop_time_s(20.0, SIM_STAGE.limits())  # a quick stop from a 20 mm/s move (13 ms)


def ramps_s(speed: float) -> float:
    """At most what the ramps of a rest-to-rest move add to its constant-speed time."""
    return 2.0 * (speed / SIM_STAGE.accel_mm_s2 + SIM_STAGE.accel_mm_s2 / SIM_STAGE.jerk_mm_s3)


class Watch:
    """Every sample of some keys, decoded, with waits on predicates (no sleeps)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.cv = threading.Condition()
        self.items: dict[type, list[Any]] = {BaseState: [], BaseEvent: [], WorldState: []}
        self._subs = [
            session.declare_subscriber(keys.base_state, lambda s: self._add(s, BaseState)),
            session.declare_subscriber(keys.base_events, lambda s: self._add(s, BaseEvent)),
            session.declare_subscriber(keys.sim_world, lambda s: self._add(s, WorldState)),
        ]

    def _add(self, sample: zenoh.Sample, typ: type) -> None:
        msg = decode(sample.payload.to_bytes(), typ)
        with self.cv:
            self.items[typ].append(msg)
            self.cv.notify_all()

    def n(self, typ: type) -> int:
        with self.cv:
            return len(self.items[typ])

    def wait(self, typ: type, pred: Callable[[Any], bool], timeout: float = 5.0, after: int = 0) -> Any:
        with self.cv:
            ok = self.cv.wait_for(lambda: any(pred(x) for x in self.items[typ][after:]), timeout)
            last = self.items[typ][-1] if self.items[typ] else None
            assert ok, f"no such {typ.__name__} within {timeout} s; last: {last}"
            return next(x for x in self.items[typ][after:] if pred(x))

    def since(self, typ: type, k: int) -> list[Any]:
        with self.cv:
            return list(self.items[typ][k:])

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class Client:
    """A commanding client: its liveliness token and a heartbeat every 20 ms (the contract) until `silence()`."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str = "task", beat: bool = True) -> None:
        self.session, self.keys, self.name = session, keys, name
        self.token = session.liveliness().declare_token(keys.alive(name))
        self.last_beat_ns = 0
        self.beats: list[int] = []  # every heartbeat's stamp: a starved beat thread is a real silence
        self.n = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        if beat:
            self._thread.start()

    def _beat(self) -> None:
        pub = self.session.declare_publisher(self.keys.safety_heartbeat)
        seq = 0
        try:
            while not self._stop.wait(0.02):
                stamp = time.time_ns()
                pub.put(encode(Heartbeat(stamp_ns=stamp, seq=seq, client=self.name)))
                self.last_beat_ns = stamp
                self.beats.append(stamp)
                seq += 1
        finally:
            pub.undeclare()

    def silence(self) -> int:
        """Stop beating (the token stays); returns the stamp of the last heartbeat sent."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        return self.last_beat_ns

    def __call__(self, cmd: BaseCmd, timeout: float = 10.0, **kw: Any) -> BaseReply:
        self.n += 1
        req = BaseRequest(id=f"{self.name}-{self.n}", stamp_ns=time.time_ns(), seq=self.n, cmd=cmd,
                          client=kw.pop("client", self.name), **kw)
        return request(self.session, self.keys.base_cmd, req, BaseReply, timeout_s=timeout)

    def reject(self, cmd: BaseCmd, code: str, **kw: Any) -> RequestError:
        with pytest.raises(RequestError) as ei:
            self(cmd, **kw)
        assert ei.value.code == code, ei.value
        assert ei.value.rid == f"{self.name}-{self.n}"
        return ei.value

    def close(self) -> None:
        self.silence()
        self.token.undeclare()


class Rig:
    def __init__(self, c: Client, w: Watch, sim: Any, plat: Any) -> None:
        self.c, self.w, self.sim, self.plat = c, w, sim, plat


@contextmanager
def stage(start_service: Any, session: zenoh.Session, keys: Keys, **client_kw: Any) -> Iterator[Rig]:
    w = Watch(session, keys)
    c = Client(session, keys, **client_kw)
    try:
        sim = start_service("sim")
        plat = start_service("platform")
        yield Rig(c, w, sim, plat)
    finally:
        c.close()
        w.close()


def raw_error(session: zenoh.Session, key: str, payload: bytes) -> ErrorReply:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None, replies
    return decode(replies[0].err.payload.to_bytes(), ErrorReply)


def moving_move(c: Client, w: Watch, delta: list[float], speed: float = 20.0) -> tuple[BaseReply, BaseState]:
    """Start a move without waiting and return its reply and the first state that shows it moving."""
    k = w.n(BaseState)
    rep = c(BaseCmd.MOVE, delta_mm=delta, speed_mm_s=speed)
    assert rep.result == "accepted" and rep.status is BaseStatus.MOVING and rep.moving
    st = w.wait(BaseState, lambda s: s.moving and s.active_cmd_id == rep.id, after=k)
    return rep, st


def still(w: Watch, k: int, cycles: int = 10) -> list[BaseState]:
    """The next `cycles` states from index k: none moves and the offset does not change."""
    w.wait(BaseState, lambda s: True, after=k + cycles)
    states = w.since(BaseState, k)
    assert states and not any(s.moving for s in states), [s for s in states if s.moving][:1]
    assert len({tuple(s.offset_mm) for s in states}) == 1, {tuple(s.offset_mm) for s in states}
    return states


# --- life cycle, motion, rejections -------------------------------------------------------------------
def test_starts_disabled_then_enable_move_goto_stop(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        st = w.wait(BaseState, lambda s: True)
        assert st.status is BaseStatus.DISABLED and not st.moving and st.backend == "sim" and st.connected
        c.reject(BaseCmd.MOVE, "disabled", delta_mm=[0.0, 0.0, 10.0])
        rep = c(BaseCmd.STATUS)
        assert rep.result == "status" and rep.status is BaseStatus.DISABLED and rep.station == "home"
        rep = c(BaseCmd.ENABLE)
        assert rep.result == "enabled" and rep.status is BaseStatus.IDLE
        w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.ENABLED)

        rep = c(BaseCmd.MOVE, delta_mm=[5.0, -4.0, 10.0], speed_mm_s=100.0, wait=True)
        assert rep.result == "arrived" and rep.reason is DoneReason.COMPLETED and not rep.moving, rep
        assert rep.offset_mm == pytest.approx([5.0, -4.0, 10.0], abs=1e-6) and rep.status is BaseStatus.IDLE
        const_s = math.hypot(5.0, 4.0, 10.0) / 100.0  # the old constant-speed time; jerk-limited ramps add to it
        assert const_s < rep.duration_s < const_s + ramps_s(100.0)
        ev = w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.DONE and e.cmd_id == rep.id)
        assert ev.reason is DoneReason.COMPLETED and ev.client == "task"
        rep = c(BaseCmd.GOTO, station="patient", wait=True)
        assert rep.result == "arrived" and rep.station == "patient" and rep.offset_mm == pytest.approx([0, 0, 0])

        # A waiting move answered by a stop: both replies come once the stage is at rest.
        waiting: list[BaseReply] = []
        mover = threading.Thread(target=lambda: waiting.append(
            c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 100.0], speed_mm_s=20.0, wait=True)))
        k = w.n(BaseState)
        mover.start()
        st = w.wait(BaseState, lambda s: s.moving and s.velocity_mm_s[2] > 19.99, after=k)  # after its ramp
        assert st.status is BaseStatus.MOVING and st.velocity_mm_s == pytest.approx([0.0, 0.0, 20.0], abs=1e-6)
        assert all(0.0 <= s.velocity_mm_s[2] <= 20.0 + 1e-6 for s in w.since(BaseState, k))
        c.reject(BaseCmd.GOTO, "busy", station="home")
        stop = c(BaseCmd.STOP)
        assert stop.result == "stopped" and not stop.moving and stop.velocity_mm_s == [0.0, 0.0, 0.0]
        assert stop.status is BaseStatus.IDLE
        mover.join(10.0)
        assert waiting and waiting[0].result == "stopped" and waiting[0].reason is DoneReason.STOPPED
        assert 0.0 < waiting[0].offset_mm[2] < 100.0 and waiting[0].offset_mm == stop.offset_mm
        still(w, w.n(BaseState))
        # A stop at rest is acknowledged the same way.
        assert c(BaseCmd.STOP).result == "stopped"
        rep = c(BaseCmd.DISABLE)
        assert rep.result == "disabled" and rep.status is BaseStatus.DISABLED
        c.reject(BaseCmd.GOTO, "disabled", station="home")


def test_bad_requests_are_rejected_by_name_and_nothing_moves(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        k = w.n(BaseState)
        w.wait(BaseState, lambda s: True, after=k)
        key = keys.base_cmd
        e = raw_error(session, key, b"{not json")
        assert e.id is None and e.error.code == "malformed"
        e = raw_error(session, key, b'{"id":"x1","stamp_ns":1,"seq":0,"cmd":"fly"}')
        assert e.id == "x1" and e.error.code == "invalid_message" and "cmd" in e.error.message
        e = raw_error(session, key, b'{"id":"x2","stamp_ns":1,"seq":0,"cmd":"move","client":"task",'
                                    b'"delta_mm":[0,0,1e999]}')
        assert e.error.code == "invalid_message" and "delta_mm" in e.error.message
        e = raw_error(session, key, b'{"id":"x3","stamp_ns":1,"seq":0,"cmd":"move","client":"task",'
                                    b'"delta_mm":[0,0,NaN]}')
        assert e.error.code == "malformed"
        e = raw_error(session, key, b'{"id":"x4","stamp_ns":1,"seq":0,"cmd":"move","client":"task",'
                                    b'"delta_mm":[0,0,1],"speed_mm_s":0.0}')
        assert e.error.code == "invalid_message" and "speed_mm_s" in e.error.message
        e = raw_error(session, key, b'{"id":"x5","stamp_ns":1,"seq":0,"cmd":"move","client":"task",'
                                    b'"delta_mm":[0,0,1],"speed_mm_s":0.01}')
        assert e.error.code == "invalid_message" and ">= 0.1" in e.error.message
        e = raw_error(session, key, b'{"id":"x6","stamp_ns":1,"seq":0,"cmd":"move","client":"task",'
                                    b'"delta_mm":[0,0,1],"speed_mm_s":' + b"9" * 400 + b"}")
        assert e.error.code in ("invalid_message", "malformed")
        e = raw_error(session, key, b'{"id":"x7","stamp_ns":1,"seq":0,"cmd":"move","client":"task",'
                                    b'"delta_mm":[0,0,1],"warp":9}')
        assert e.error.code == "invalid_message" and "warp" in e.error.message
        e = raw_error(session, key, b'{"id":"x8","stamp_ns":1,"seq":0,"cmd":"goto","client":"' + b"a" * 5000 + b'"}')
        assert e.error.code == "invalid_message" and "client" in e.error.message
        c.reject(BaseCmd.MOVE, "out_of_range", delta_mm=[0.0, 0.0, 400.0])  # beyond the 150 mm travel
        c.reject(BaseCmd.MOVE, "out_of_range", delta_mm=[0.0, 0.0, 10.0], speed_mm_s=300.0)  # above max speed
        err = c.reject(BaseCmd.MOVE, "out_of_range", delta_mm=[0.0, 0.0, 100.0], speed_mm_s=0.1)  # 1000 s
        assert "max_motion_s" in err.message
        err = c.reject(BaseCmd.GOTO, "unknown_station", station="kitchen")
        assert "tube_rack" in err.message
        c.reject(BaseCmd.GOTO, "bad_request")
        c.reject(BaseCmd.GOTO, "bad_request", station="home", delta_mm=[1.0, 0.0, 0.0])
        c.reject(BaseCmd.MOVE, "bad_request")
        c.reject(BaseCmd.MOVE, "no_client", client=None, delta_mm=[1.0, 0.0, 0.0])
        c.reject(BaseCmd.MOVE, "no_client", client="ghost", delta_mm=[1.0, 0.0, 0.0])
        assert c(BaseCmd.STATUS).status is BaseStatus.IDLE
        states = still(w, k, cycles=5)
        assert states[-1].offset_mm == [0.0, 0.0, 0.0]


# --- safety: e-stop, deadman, the operator's clear, no resume -------------------------------------------
def test_estop_latches_within_one_cycle_and_holds_after_clear(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        rep, _ = moving_move(c, w, [0.0, 0.0, 100.0])
        sent = time.time_ns()
        session.put(keys.safety_estop, encode(EStop(stamp_ns=sent, seq=0, source="test", reason="red button")))
        hit = w.wait(BaseState, lambda s: s.status is BaseStatus.ESTOP)
        assert hit.estop_ns is not None and not hit.moving and hit.velocity_mm_s == [0.0, 0.0, 0.0]
        states = w.since(BaseState, 0)
        i = states.index(hit)
        # The state before was a moving one from a cycle that started before the e-stop arrived.
        assert states[i - 1].seq == hit.seq - 1 and states[i - 1].moving
        latency = (hit.stamp_ns - sent) / 1e9
        print(f"e-stop sent -> stage stopped and latched: {latency * 1e3:.1f} ms (cycle {PERIOD_S * 1e3:.0f} ms)")
        assert (hit.stamp_ns - hit.estop_ns) / 1e9 <= PERIOD_S + 0.03
        ev = w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.DONE and e.cmd_id == rep.id)
        assert ev.reason is DoneReason.ESTOP
        w.wait(WorldState, lambda x: not x.base.moving and x.stamp_ns > hit.stamp_ns)
        c.reject(BaseCmd.MOVE, "estop", delta_mm=[0.0, 0.0, 1.0])
        c.reject(BaseCmd.ENABLE, "estop")
        assert c(BaseCmd.STOP).status is BaseStatus.ESTOP  # a stop is always acknowledged
        # An old client's clear_fault on base/cmd, and bad clears: refused, naming the field; still latched.
        k = w.n(BaseState)
        e = raw_error(session, keys.base_cmd, old_clear_fault("old-1"))
        assert e.id == "old-1" and e.error.code == "invalid_message", e
        assert "clear_fault" in e.error.message and "$.cmd" in e.error.message, e
        assert_bad_clears_refused(session, keys)
        w.wait(BaseState, lambda s: True, after=w.n(BaseState) + 3)
        assert all(s.status is BaseStatus.ESTOP for s in w.since(BaseState, k))
        e2 = c.reject(BaseCmd.MOVE, "estop", delta_mm=[0.0, 0.0, 1.0])
        assert 'e-stop by test: "red button"' in e2.message and "safety/clear" in e2.message, e2
        # The operator's clear: answered after the cycle that applied it, with that cycle's measurement.
        wait_released(hit.stamp_ns)  # one e-stop sample: released once RELEASE_S has passed without another
        rep = one_clear(session, keys, "clr-1", "platform", reason="button released")
        assert rep.ok and rep.cleared and rep.status == "idle", rep
        assert rep.latched_reason == 'e-stop by test: "red button"', rep
        assert not rep.moving and rep.enabled and rep.station == "home" and rep.velocity_mm_s == [0.0] * 3
        st = w.wait(BaseState, lambda s: s.seq == rep.state_seq, after=k)
        assert st.status is BaseStatus.IDLE and st.offset_mm == rep.position_mm and st.stamp_ns == rep.measured_ns
        assert all(s.status is BaseStatus.ESTOP for s in w.since(BaseState, k) if s.seq < st.seq)
        ev = w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.CLEARED)
        assert ev.detail == "by operator: button released"
        still(w, w.n(BaseState))  # holds: the interrupted move never resumes
        assert c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, -5.0], speed_mm_s=100.0, wait=True).result == "arrived"


def test_deadman_stops_the_stage_when_the_heartbeat_stops(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        waiting: list[BaseReply] = []
        k = w.n(BaseState)
        mover = threading.Thread(target=lambda: waiting.append(
            c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 100.0], speed_mm_s=20.0, wait=True)))
        mover.start()
        w.wait(BaseState, lambda s: s.moving, after=k)
        fast = w.wait(BaseState, lambda s: s.velocity_mm_s[2] > 19.99, after=k)  # at speed
        c.silence()
        began = w.wait(BaseState, lambda s: s.velocity_mm_s[2] < 19.99 and s.stamp_ns > fast.stamp_ns, after=k)
        stopped = w.wait(BaseState, lambda s: not s.moving and s.stamp_ns > began.stamp_ns, after=k)
        # The silence the deadman saw began at the last beat sent before the stage slowed: normally the one
        # silence() ended, but on a starved machine this test's own beat thread can stall for longer than the
        # deadman first -- a real silence, which the stage must (and does) answer the same way.
        last = max(b for b in c.beats if b < began.stamp_ns)
        t_began, dt = (began.stamp_ns - last) / 1e9, (stopped.stamp_ns - last) / 1e9
        print(f"last heartbeat -> stage decelerating: {t_began * 1e3:.1f} ms (deadman {DEADMAN_S * 1e3:.0f} ms), "
              f"at rest: {dt * 1e3:.1f} ms (the stop ramp from 20 mm/s: {STOP_20_S * 1e3:.0f} ms)")
        assert DEADMAN_S <= t_began <= 0.150 + PERIOD_S  # the stop is commanded, then seen one cycle later
        assert dt - t_began <= STOP_20_S + 2 * PERIOD_S + 0.03
        # A controlled stop: only slowing down, within the stage's deceleration.
        ramp = [s for s in w.since(BaseState, k) if began.seq - 1 <= s.seq <= stopped.seq]
        assert all(b.velocity_mm_s[2] <= a.velocity_mm_s[2] + 1e-6 for a, b in itertools.pairwise(ramp))
        mover.join(10.0)
        assert waiting and waiting[0].result == "stopped" and waiting[0].reason is DoneReason.DEADMAN
        ev = w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.DONE and e.reason is DoneReason.DEADMAN)
        assert "heartbeat" in ev.detail
        assert stopped.status is BaseStatus.IDLE  # a deadman stop is not a fault: the client may come back
        still(w, w.n(BaseState))


# --- the sim link: the simulated controller's side of the deadman ---------------------------------------
def test_sim_stage_stops_by_itself_when_the_platform_freezes_and_holds_after(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        moving_move(c, w, [0.0, 0.0, 100.0])
        pid = r.plat.proc.pid
        kw = w.n(WorldState)
        w.wait(WorldState, lambda x: x.base.moving, after=kw)
        os.kill(pid, signal.SIGSTOP)
        frozen = time.time_ns()
        try:
            st = w.wait(WorldState, lambda x: not x.base.moving, after=w.n(WorldState))
            dt = (st.stamp_ns - frozen) / 1e9
            text = next(e for e in st.events if "link timeout" in e)
            print(f"platform frozen -> sim stage stopped: {dt * 1e3:.1f} ms ({text})")
            silent = float(text.split("for ")[1].split(" s")[0])
            assert LINK_TIMEOUT_S - 0.001 <= silent <= LINK_TIMEOUT_S + 0.05  # the text rounds to 1 ms
            assert dt <= LINK_TIMEOUT_S + 0.1 + STOP_20_S  # with its stop ramp
        finally:
            os.kill(pid, signal.SIGCONT)
        # Back: the platform finds the controller's latched fault and holds until the operator's clear.
        st = w.wait(BaseState, lambda s: s.status is BaseStatus.FAULT, after=w.n(BaseState))
        assert "link timeout" in (st.fault or "") and not st.moving
        c.reject(BaseCmd.MOVE, "fault", delta_mm=[0.0, 0.0, 1.0])
        rep = one_clear(session, keys, "clr-1", "platform")
        assert rep.ok and rep.cleared and rep.status == "idle" and not rep.moving
        assert "link timeout" in (rep.latched_reason or "")
        still(w, w.n(BaseState))


def test_platform_killed_mid_move_sim_stage_stops_and_a_new_platform_holds(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        moving_move(c, w, [0.0, 0.0, 100.0])
        w.wait(WorldState, lambda x: x.base.moving, after=w.n(WorldState))
        r.plat.kill()
        killed = time.time_ns()
        st = w.wait(WorldState, lambda x: not x.base.moving, after=w.n(WorldState))
        dt = (st.stamp_ns - killed) / 1e9
        print(f"platform killed -> sim stage stopped: {dt * 1e3:.1f} ms")
        assert any("link timeout" in e for e in st.events) and dt <= LINK_TIMEOUT_S + 0.1 + STOP_20_S
        # A new platform process starts disabled, finds the controller's latched fault and holds.
        k = w.n(BaseState)
        start_service("platform")
        st = w.wait(BaseState, lambda s: s.status is BaseStatus.FAULT, after=k)
        assert "link timeout" in (st.fault or "") and not st.moving
        c.reject(BaseCmd.ENABLE, "fault")
        rep = one_clear(session, keys, "clr-1", "platform")
        assert rep.ok and rep.status == "disabled" and rep.enabled is False  # clearing does not enable
        still(w, w.n(BaseState))
        c(BaseCmd.ENABLE)
        assert c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, -5.0], speed_mm_s=100.0, wait=True).result == "arrived"


@pytest.fixture
def own_router() -> Iterator[tuple[str, list[zenoh.Session]]]:
    """A router this test may kill (and bring back on the same port)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    routers = [open_router(ep)]
    try:
        yield ep, routers
    finally:
        for rt in routers:
            rt.close()


def test_router_killed_mid_move_sim_stage_stops(own_router, tmp_path):
    ep, routers = own_router
    s = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[ep]))
    keys = Keys("swab")
    procs: list[ServiceProcess] = []
    w = Watch(s, keys)
    c = Client(s, keys)
    try:
        for name in ("sim", "platform"):
            procs.append(ServiceProcess(name, ROOT / f"configs/{name}.toml", ep, log_dir=tmp_path))
            assert not wait_alive(s, [keys.alive(name)], 20.0), procs[-1].output()
        c(BaseCmd.ENABLE)
        moving_move(c, w, [0.0, 0.0, 100.0], speed=20.0)
        w.wait(WorldState, lambda x: x.base.moving, after=w.n(WorldState) + 2)
        routers.pop().close()
        last = w.since(WorldState, w.n(WorldState) - 1)[0]  # the last sample that made it out
        assert last.base.moving
        # Nobody can see the stage now. The router comes back: the stage stood still since, a few mm after the
        # last sample before the kill (it travelled 43 mm before the stage had its own deadman).
        routers.append(open_router(ep))
        back = time.time_ns()
        after = w.wait(WorldState, lambda x: x.stamp_ns > back, timeout=20.0, after=w.n(WorldState))
        text = next(e for e in after.events if "link timeout" in e)
        silent = float(text.split("for ")[1].split(" s")[0])
        moved = after.base.offset_mm[2] - last.base.offset_mm[2]
        print(f"router closed: {text}; travel after the last sample before: {moved:.2f} mm")
        assert LINK_TIMEOUT_S - 0.001 <= silent <= LINK_TIMEOUT_S + 0.05  # the text rounds to 1 ms
        assert not after.base.moving and 0.0 <= moved <= 20.0 * (LINK_TIMEOUT_S + 0.15 + STOP_20_S / 2)
        # The platform holds too: the link was lost and the controller latched its fault.
        st = w.wait(BaseState, lambda x: x.status is BaseStatus.FAULT, timeout=10.0, after=w.n(BaseState))
        assert not st.moving
    finally:
        c.close()
        w.close()
        for p in reversed(procs):
            p.stop()
        s.close()


def test_simulator_restart_is_a_fault_and_nothing_resumes(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        rep, _ = moving_move(c, w, [0.0, 0.0, 100.0])
        assert r.sim.stop() == 0
        st = w.wait(BaseState, lambda s: s.status is BaseStatus.FAULT, after=w.n(BaseState))
        assert "link lost" in (st.fault or "") and not st.connected
        ev = w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.DONE and e.cmd_id == rep.id)
        assert ev.reason is DoneReason.FAULT
        c.reject(BaseCmd.MOVE, "fault", delta_mm=[0.0, 0.0, 1.0])
        k = w.n(BaseState)
        start_service("sim")  # a fresh world: the stage is back at home, at rest
        st = w.wait(BaseState, lambda s: s.connected, after=k)
        assert st.status is BaseStatus.FAULT and not st.moving  # reconnected, still holding
        rep = one_clear(session, keys, "clr-1", "platform")
        assert rep.ok and rep.cleared and rep.status == "idle"
        still(w, w.n(BaseState))
        assert c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 5.0], speed_mm_s=100.0, wait=True).result == "arrived"
