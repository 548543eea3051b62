"""The stage at rest: cycle, sim link and base/state at 10 Hz; a command or an e-stop wakes the loop at once."""

from __future__ import annotations

import os
import signal
import statistics
import threading
import time

import pytest
import zenoh

from services.common.messages import encode
from services.interfaces.platform import BaseCmd, BaseState, BaseStatus
from services.interfaces.safety import EStop
from services.interfaces.sim_stage import SimStageCmd, SimStageRequest
from services.sim.link import StageLink
from services.sim.stage import BaseStage, StageParams

from .test_platform import PERIOD_S, Watch, stage
from .test_sim_stage import STATION

IDLE_S = 1 / 10.0  # configs/platform.toml idle_rate_hz = idle_state_hz = 10


def states_over(w: Watch, t0_ns: int, window_s: float) -> list[BaseState]:
    """The states stamped in [t0, t0 + window) by the service's clock: waits for one stamped after it."""
    end = t0_ns + int(window_s * 1e9)
    w.wait(BaseState, lambda s: s.stamp_ns >= end, timeout=window_s + 10.0)
    return [s for s in w.since(BaseState, 0) if t0_ns <= s.stamp_ns < end]


def resting(w: Watch) -> BaseState:
    """A state that proves the loop rests: the first of two consecutive still states a rest period apart."""
    k = w.n(BaseState)

    def idle_pair(s: BaseState) -> bool:
        prev = [p for p in w.items[BaseState][k:] if p.seq == s.seq - 1]
        return bool(prev) and not s.moving and s.stamp_ns - prev[0].stamp_ns >= 0.8 * IDLE_S * 1e9

    return w.wait(BaseState, idle_pair, after=k, timeout=10.0)


class LinkCounter:
    """Counts the platform's sim-stage link requests (a second queryable on the key that never answers)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.lock = threading.Lock()
        self.rx: list[float] = []
        self.q = session.declare_queryable(key, self._on)

    def _on(self, query: zenoh.Query) -> None:
        with self.lock:
            self.rx.append(time.monotonic())
        query.drop()

    def count(self, t0: float, t1: float) -> int:
        with self.lock:
            return sum(t0 <= t < t1 for t in self.rx)

    def close(self) -> None:
        self.q.undeclare()


@pytest.mark.integration
def test_rest_rates_moving_rates_and_a_command_at_rest_wakes_the_loop(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        st = resting(w)
        # At rest: base/state and the link exchange at about 10 Hz (was 50 Hz).
        link = LinkCounter(session, keys.sim_stage_cmd)
        try:
            t0 = time.monotonic()
            rest = states_over(w, st.stamp_ns, 2.0)
            n_link = link.count(t0, time.monotonic())
            span = time.monotonic() - t0
        finally:
            link.close()
        print(f"\nat rest: {len(rest)} base states in 2 s, {n_link} link requests in {span:.2f} s")
        assert 10 <= len(rest) <= 30 and all(not s.moving and s.status is BaseStatus.IDLE for s in rest)
        assert [s.seq for s in rest] == list(range(rest[0].seq, rest[0].seq + len(rest)))
        assert n_link <= 20 * span  # 10 Hz, against 50 Hz before (with a margin for stalls)

        # A command at rest is taken by a cycle at once (within one active period), not at the next rest cycle.
        lat = []
        for _ in range(5):
            resting(w)
            sent = time.time_ns()
            rep = c(BaseCmd.STATUS)
            lat.append((rep.stamp_ns - sent) * 1e-9)
        print("status at rest: sent -> applied " + ", ".join(f"{x * 1e3:.1f}" for x in lat) + " ms")
        assert statistics.median(lat) <= PERIOD_S + 0.03 < IDLE_S

        # Moving: every cycle at the control rate; the reply at arrival and the first at-rest state at once.
        k = w.n(BaseState)
        rep = c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 20.0], speed_mm_s=40.0, wait=True)
        assert rep.result == "arrived"
        moving = [s for s in w.since(BaseState, k) if s.moving]
        span = (moving[-1].stamp_ns - moving[0].stamp_ns) * 1e-9
        assert len(moving) / span >= 0.5 / PERIOD_S, (len(moving), span)  # loose: seq proves every cycle
        assert [s.seq for s in moving] == list(range(moving[0].seq, moving[-1].seq + 1))
        at_rest = w.wait(BaseState, lambda s: not s.moving and s.seq > moving[-1].seq, after=k)
        assert at_rest.seq == moving[-1].seq + 1 and at_rest.stamp_ns >= rep.stamp_ns
        assert at_rest.offset_mm == rep.offset_mm
        # Then at rest again (the loop slows down after its 0.1 s tail).
        resting(w)


@pytest.mark.integration
def test_estop_at_rest_latches_within_one_cycle(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        st = resting(w)
        session.put(keys.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=0, source="test", reason="rest")))
        hit = w.wait(BaseState, lambda s: s.status is BaseStatus.ESTOP)
        assert hit.estop_ns is not None and hit.seq > st.seq
        lat = (hit.stamp_ns - hit.estop_ns) * 1e-9
        print(f"\ne-stop at rest: received -> latched state {lat * 1e3:.1f} ms (rest period {IDLE_S * 1e3:.0f} ms)")
        assert lat <= PERIOD_S + 0.03  # as while moving (docs/safety.md: within one 20 ms cycle)
        c.reject(BaseCmd.MOVE, "estop", delta_mm=[0.0, 0.0, 1.0])


@pytest.mark.integration
def test_link_loss_at_rest_still_faults(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        resting(w)
        k = w.n(BaseState)
        assert r.sim.stop() == 0
        gone = time.time_ns()
        st = w.wait(BaseState, lambda s: s.status is BaseStatus.FAULT, after=k)
        print(f"\nsim stopped at rest -> link lost: {(st.stamp_ns - gone) * 1e-6:.0f} ms")
        assert "link lost" in (st.fault or "") and not st.connected and not st.moving
        c.reject(BaseCmd.MOVE, "fault", delta_mm=[0.0, 0.0, 1.0])


@pytest.mark.integration
def test_frozen_simulator_at_rest_is_a_lost_link_within_the_documented_time(start_service, session, keys):
    """SIGSTOP the simulator at rest: its replies stop (each exchange times out after reply_timeout_s); the
    first failure switches the loop to the control rate, so max_failures in a row latch "link lost" within
    1 / idle_rate_hz + max_failures x reply_timeout_s (0.1 + 3 x 0.05 s); the faulted state follows the
    e-stop sent on the fault (one more timeout), plus scheduling (docs/platform.md "At rest")."""
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        resting(w)
        k = w.n(BaseState)
        os.kill(r.sim.proc.pid, signal.SIGSTOP)
        frozen = time.time_ns()
        try:
            st = w.wait(BaseState, lambda s: s.status is BaseStatus.FAULT, after=k)
        finally:
            os.kill(r.sim.proc.pid, signal.SIGCONT)
        took = (st.stamp_ns - frozen) * 1e-9
        bound = IDLE_S + (3 + 1) * 0.05  # + the e-stop the service sends the controller on the fault, also lost
        print(f"\nsimulator frozen at rest -> link lost: {took * 1e3:.0f} ms (bound {bound * 1e3:.0f} ms)")
        assert "link lost" in (st.fault or "") and not st.connected
        assert took <= bound + 0.15


def test_sim_link_polled_at_the_rest_rate_never_times_out_and_moving_keeps_its_timeout():
    """The simulated controller's link timeout (0.1 s) only runs while the stage moves: the host's 10 Hz
    polling at rest never trips it; the motion's own request starts it afresh, and 50 Hz polls hold it."""
    now = [0.0]
    st = BaseStage(STATION, StageParams(), "home")
    link = StageLink(st, 0.1, boot_ns=1, monotonic=lambda: now[0], cycle_s=0.01)

    def req(cmd: SimStageCmd, **kw: object) -> None:
        link.handle(SimStageRequest(id="r", stamp_ns=0, seq=0, cmd=cmd, **kw), 0, 0)  # type: ignore[arg-type]

    for i in range(300):  # 3 s at rest, one poll per 0.1 s, the simulator checking every 10 ms
        now[0] = i * 0.01
        if i % 10 == 0:
            req(SimStageCmd.STATUS)
        assert link.check() is None
    now[0] += 0.099  # the last poll was 0.1 s ago: then the motion's request
    req(SimStageCmd.MOVE, delta_mm=[0.0, 0.0, 50.0], speed_mm_s=20.0)
    for i in range(50):  # moving, polled at 50 Hz
        now[0] += 0.01
        st.step(0.01)
        if i % 2 == 1:
            req(SimStageCmd.STATUS)
        assert link.check() is None
    assert st.moving and link.fault is None
    for _ in range(11):  # silent while moving: stopped after the 0.1 s timeout, as before
        now[0] += 0.01
        st.step(0.01)
        text = link.check()
    assert text is not None and "link timeout" in text and link.fault is not None
