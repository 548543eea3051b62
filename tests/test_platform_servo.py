"""The stage's servo motion over Zenoh: the platform and the simulator as processes, setpoints on base/servo."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
import zenoh

from services.common.keys import Keys
from services.common.messages import encode
from services.interfaces.platform import BaseCmd, BaseEvent, BaseEventKind, BaseServo, BaseState, BaseStatus, DoneReason
from services.interfaces.safety import EStop
from services.platform.config import load_config as load_platform_config

from .conftest import ROOT
from .test_platform import PERIOD_S, SIM_STAGE, Client, Rig, Watch, still

pytestmark = pytest.mark.integration

PLATFORM = load_platform_config(str(ROOT / "configs/platform.toml")).platform
SERVO_TIMEOUT_S = PLATFORM.servo_timeout_s
Target = Callable[[float], tuple[list[float], list[float]]]  # seconds since the stream began -> (target, velocity)


class StageWatch(Watch):
    """base/state and base/events only: decoding sim/world at 50 Hz too would compete (GIL) with this process's
    heartbeat thread and setpoint stream, and a starved heartbeat trips the stage's deadman (0.1 s)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.cv = threading.Condition()
        self.items = {BaseState: [], BaseEvent: []}
        self._subs = [
            session.declare_subscriber(keys.base_state, lambda s: self._add(s, BaseState)),
            session.declare_subscriber(keys.base_events, lambda s: self._add(s, BaseEvent)),
        ]


@contextmanager
def stage(start_service: Any, session: zenoh.Session, keys: Keys) -> Iterator[Rig]:
    w = StageWatch(session, keys)
    c = Client(session, keys)
    try:
        yield Rig(c, w, start_service("sim"), start_service("platform"))
    finally:
        c.close()
        w.close()


class Stream:
    """A client's setpoint stream on base/servo at 50 Hz (the task's force rate), from its own thread."""

    def __init__(self, session: zenoh.Session, keys: Keys, cmd_id: str, target: Target, client: str = "task",
                 period_s: float = PERIOD_S) -> None:
        self.pub = session.declare_publisher(keys.base_servo)
        self.cmd_id, self.client, self.target, self.period_s = cmd_id, client, target, period_s
        self.t0_ns = time.time_ns()
        self.sent: list[int] = []  # stamps
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def put(self, target: list[float], velocity: list[float] | None = None, cmd_id: str | None = None,
            client: str | None = None) -> int:
        stamp = time.time_ns()
        self.pub.put(encode(BaseServo(stamp_ns=stamp, seq=len(self.sent), cmd_id=cmd_id or self.cmd_id,
                                      client=client or self.client, target_mm=target,
                                      velocity_mm_s=velocity or [0.0, 0.0, 0.0])))
        self.sent.append(stamp)
        return stamp

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            target, vel = self.target((time.time_ns() - self.t0_ns) / 1e9)
            self.put(target, vel)
            next_t += self.period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))  # pacing a publisher, not a synchronisation

    def silence(self) -> int:
        """Stop the stream; returns the last setpoint's stamp."""
        self._stop.set()
        self._thread.join(5.0)
        return self.sent[-1]

    def close(self) -> None:
        self.silence()
        self.pub.undeclare()


@contextmanager
def servo(c: Client, w: Watch, session: zenoh.Session, keys: Keys, target: Target,
          **kw: object) -> Iterator[tuple[str, Stream, BaseState]]:
    """Start a servo motion and its setpoint stream; yields (cmd_id, stream, the first state showing it)."""
    k = w.n(BaseState)
    rep = c(BaseCmd.SERVO, **kw)
    assert rep.result == "accepted" and rep.status is BaseStatus.MOVING and rep.duration_s == 0.0, rep
    st = w.wait(BaseState, lambda s: s.active_cmd_id == rep.id and s.servo_target_mm is not None, after=k)
    stream = Stream(session, keys, rep.id, target)
    try:
        yield rep.id, stream, st
    finally:
        stream.close()


def done(w: Watch, cmd_id: str, timeout: float = 5.0) -> BaseEvent:
    return w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.DONE and e.cmd_id == cmd_id, timeout=timeout)


def hold(at: list[float]) -> Target:
    return lambda _t: (list(at), [0.0, 0.0, 0.0])


# --- following ----------------------------------------------------------------------------------------
def test_servo_follows_a_5mm_0p3hz_sine_then_stops_and_a_later_setpoint_moves_nothing(start_service, session, keys):
    amp, w_rad = 5.0, 2 * math.pi * 0.3

    def sine(t: float) -> tuple[list[float], list[float]]:
        return [0.0, amp * math.sin(w_rad * t), 0.0], [0.0, amp * w_rad * math.cos(w_rad * t), 0.0]

    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        with servo(c, w, session, keys, sine, speed_mm_s=30.0, travel_mm=10.0) as (cmd_id, stream, first):
            assert first.servo_target_mm == [0.0, 0.0, 0.0] and first.moving
            k = w.n(BaseState)
            t_end = stream.t0_ns + int(4.5e9)  # 1.35 periods
            w.wait(BaseState, lambda s: s.stamp_ns > t_end, after=k, timeout=15.0)
            states = [s for s in w.since(BaseState, k) if s.active_cmd_id == cmd_id]
            # The error of where the stage is (base/state, stamped when read) from where the stream said it
            # should be at that instant: everything between the client's clock and the drive counts.
            settled = [s for s in states if s.stamp_ns > stream.t0_ns + int(1e9)]
            err = np.array([s.offset_mm[1] - sine((s.stamp_ns - stream.t0_ns) / 1e9)[0][1] for s in settled])
            gaps = np.diff(stream.sent) / 1e6
            print(f"sine 5 mm 0.3 Hz over {len(settled)} states: |error| mean {np.abs(err).mean():.3f} mm, "
                  f"p95 {np.percentile(np.abs(err), 95):.3f}, max {np.abs(err).max():.3f} (bias {err.mean():+.3f}); "
                  f"setpoint gaps at the sender p50 {np.median(gaps):.1f} ms max {gaps.max():.1f} ms")
            assert all(s.moving and s.status is BaseStatus.MOVING for s in states)
            assert all(abs(s.offset_mm[0]) < 1e-6 and abs(s.offset_mm[2]) < 1e-6 for s in states)
            assert np.abs(err).mean() < 0.3 and np.percentile(np.abs(err), 95) < 0.6, err
            seqs = [s.servo_seq for s in settled]
            assert all(q is not None for q in seqs) and seqs == sorted(seqs), seqs  # newest wins, in order
            assert not any(s.servo_limited for s in settled)  # 9.4 mm/s peak, inside the 30 mm/s cap
            assert max(abs(v) for s in states for v in s.velocity_mm_s) <= 30.0 + 1e-6
            stop = c(BaseCmd.STOP)
            assert stop.result == "stopped" and not stop.moving and stop.status is BaseStatus.IDLE, stop
            ev = done(w, cmd_id)
            assert ev.reason is DoneReason.STOPPED and "setpoints" in ev.detail, ev
            print("done:", ev.detail)
            # Setpoints after the stop (the same cmd_id, far away): dropped; the stage holds.
            k = w.n(BaseState)
            for _ in range(10):
                stream.put([0.0, 8.0, 8.0])
            states = still(w, k, cycles=10)
            assert states[-1].offset_mm == stop.offset_mm and states[-1].servo_target_mm is None
        assert c(BaseCmd.MOVE, delta_mm=[0.0, 1.0, 0.0], wait=True).result == "arrived"  # the stage is free again


def test_setpoint_silence_stops_the_servo_within_its_timeout_and_a_stop_ramp(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)

        def ramp(t: float) -> tuple[list[float], list[float]]:  # 10 mm/s along z: moving when it falls silent
            return [0.0, 0.0, 10.0 * t], [0.0, 0.0, 10.0]

        with servo(c, w, session, keys, ramp, speed_mm_s=20.0, travel_mm=20.0) as (cmd_id, stream, _):
            k = w.n(BaseState)
            half = stream.t0_ns + int(0.5e9)  # half a second of setpoints first, moving at 10 mm/s
            w.wait(BaseState, lambda s: s.stamp_ns > half and s.velocity_mm_s[2] > 9.5, after=k)
            last = stream.silence()  # the client's heartbeat goes on: only the setpoints stop
            began = w.wait(BaseState, lambda s: s.stamp_ns > last and s.velocity_mm_s[2] < 9.0, after=k)
            stopped = w.wait(BaseState, lambda s: not s.moving and s.stamp_ns > last, after=k)
            ev = done(w, cmd_id)
            t_began, t_rest = (began.stamp_ns - last) / 1e9, (stopped.stamp_ns - last) / 1e9
            print(f"last setpoint -> stage slowing {t_began * 1e3:.0f} ms, at rest {t_rest * 1e3:.0f} ms "
                  f"(servo_timeout_s {SERVO_TIMEOUT_S * 1e3:.0f} ms): {ev.detail}")
            assert ev.reason is DoneReason.DEADMAN and "no setpoint on base/servo" in ev.detail, ev
            assert stopped.status is BaseStatus.IDLE  # not a fault: the client may start again
            # The platform extrapolates the last setpoint for two cycles and the stage its target 50 ms more,
            # so it slows before the timeout too; at rest within the timeout, one cycle to see it, the ramp.
            assert t_rest <= SERVO_TIMEOUT_S + 3 * PERIOD_S + 0.05, t_rest
            travelled = stopped.offset_mm[2] - 10.0 * (last - stream.t0_ns) / 1e9
            assert travelled < 10.0 * (SERVO_TIMEOUT_S + 2 * PERIOD_S), travelled  # never beyond the stream's path


def test_setpoints_of_another_cmd_id_or_client_are_ignored(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        with servo(c, w, session, keys, hold([0.0, 0.0, 0.0]), speed_mm_s=20.0) as (cmd_id, stream, _):
            k = w.n(BaseState)
            for i in range(25):
                stream.put([0.0, 0.0, 5.0], cmd_id="task-99")
                stream.put([0.0, 5.0, 0.0], client="intruder")
                if i % 5 == 0:
                    w.wait(BaseState, lambda s: True, after=w.n(BaseState))  # spread them over cycles
            w.wait(BaseState, lambda s: True, after=w.n(BaseState) + 10)
            states = w.since(BaseState, k)
            assert all(s.offset_mm == [0.0, 0.0, 0.0] and s.velocity_mm_s == [0.0, 0.0, 0.0] for s in states)
            assert all(s.servo_target_mm == [0.0, 0.0, 0.0] and s.moving for s in states)
            c(BaseCmd.STOP)
            ev = done(w, cmd_id)
            assert ev.reason is DoneReason.STOPPED, ev
            assert "25 client" in ev.detail and "25 cmd_id" in ev.detail, ev.detail


def test_travel_box_and_speed_cap_clamp_the_setpoint_and_base_state_says_so(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        rep = c(BaseCmd.MOVE, delta_mm=[0.0, 0.0, 4.0], speed_mm_s=50.0, wait=True)
        start = rep.offset_mm
        # 9 mm up, 3 mm along x with a 40 mm/s feed-forward: the box (2 mm) and the cap (5 mm/s) both apply.
        with servo(c, w, session, keys, lambda _t: ([3.0, 0.0, 13.0], [40.0, 0.0, 0.0]), speed_mm_s=5.0,
                   travel_mm=2.0) as (cmd_id, _stream, _):
            k = w.n(BaseState)
            wall = [2.0, 0.0, start[2] + 2.0]
            end = w.wait(BaseState, lambda s: s.servo_target_mm == pytest.approx(wall, abs=1e-6), after=k)
            w.wait(BaseState, lambda s: s.offset_mm == pytest.approx(wall, abs=1e-3), after=k)
            w.wait(BaseState, lambda s: True, after=w.n(BaseState) + 10)  # held there
            states = [s for s in w.since(BaseState, k) if s.active_cmd_id == cmd_id]
            assert all(s.servo_limited for s in states if s.servo_seq is not None)
            over = max(max(s.offset_mm[0] - 2.0, s.offset_mm[2] - wall[2]) for s in states)
            print(f"travel box 2 mm at 5 mm/s: the stage's largest excursion past a wall {over * 1e3:.2f} um")
            assert all(-2.0 - 1e-6 <= s.offset_mm[0] <= 2.0 + 1e-6 for s in states)  # the stage never passes it
            assert all(start[2] - 1e-6 <= s.offset_mm[2] <= wall[2] + 1e-6 for s in states)
            # The applied setpoint moves at most 5 mm/s (x and z together): 2.8 mm take >= 0.56 s.
            first = next(s for s in states if s.servo_seq is not None)
            assert (end.stamp_ns - first.stamp_ns) / 1e9 >= math.hypot(2.0, 2.0) / 5.0 - 2 * PERIOD_S
            # Per axis within the cap (the drives' limit, docs/platform.md "Servo").
            assert max(abs(v) for s in states for v in s.velocity_mm_s) <= 5.0 + 1e-6
            c(BaseCmd.STOP)
            assert done(w, cmd_id).reason is DoneReason.STOPPED


def test_servo_refused_when_disabled_latched_busy_or_out_of_bounds(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c.reject(BaseCmd.SERVO, "disabled")
        c(BaseCmd.ENABLE)
        c.reject(BaseCmd.SERVO, "out_of_range", speed_mm_s=PLATFORM.servo_max_speed_mm_s + 1.0)
        c.reject(BaseCmd.SERVO, "out_of_range", travel_mm=PLATFORM.servo_max_travel_mm + 1.0)
        c.reject(BaseCmd.SERVO, "bad_request", wait=True)
        c.reject(BaseCmd.SERVO, "bad_request", delta_mm=[0.0, 0.0, 1.0])
        c.reject(BaseCmd.SERVO, "no_client", client=None)
        c.reject(BaseCmd.SERVO, "no_client", client="ghost")
        with servo(c, w, session, keys, hold([0.0, 0.0, 0.0])) as (cmd_id, _stream, _):
            c.reject(BaseCmd.SERVO, "busy")
            c.reject(BaseCmd.MOVE, "busy", delta_mm=[0.0, 0.0, 1.0])
            c(BaseCmd.STOP)
            done(w, cmd_id)
        session.put(keys.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=0, source="test", reason="latch")))
        w.wait(BaseState, lambda s: s.status is BaseStatus.ESTOP)
        c.reject(BaseCmd.SERVO, "estop")
        still(w, w.n(BaseState), cycles=5)


def test_estop_during_servo_stops_at_once(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)

        def ramp(t: float) -> tuple[list[float], list[float]]:
            return [0.0, 0.0, 15.0 * t], [0.0, 0.0, 15.0]

        with servo(c, w, session, keys, ramp, speed_mm_s=20.0, travel_mm=20.0) as (cmd_id, stream, _):
            k = w.n(BaseState)
            w.wait(BaseState, lambda s: s.velocity_mm_s[2] > 14.0, after=k)
            sent = time.time_ns()
            session.put(keys.safety_estop, encode(EStop(stamp_ns=sent, seq=0, source="test", reason="flinch")))
            hit = w.wait(BaseState, lambda s: s.status is BaseStatus.ESTOP, after=k)
            assert not hit.moving and hit.velocity_mm_s == [0.0, 0.0, 0.0] and hit.servo_target_mm is None
            assert hit.estop_ns is not None and (hit.stamp_ns - hit.estop_ns) / 1e9 <= PERIOD_S + 0.03
            ev = done(w, cmd_id)
            assert ev.reason is DoneReason.ESTOP, ev
            # The stream goes on: nothing moves while latched.
            states = still(w, w.n(BaseState), cycles=10)
            assert all(s.status is BaseStatus.ESTOP for s in states)
            assert stream.sent[-1] > hit.stamp_ns


def test_sim_stage_servo_follows_within_its_limits_and_stops_on_link_silence():
    """In-process: the simulated controller's servo mode (Ruckig online) and its link timeout."""
    from services.interfaces.sim_stage import SimStageCmd, SimStageRequest
    from services.sim.link import StageLink
    from services.sim.stage import BaseStage, StageError
    from services.station.station import load_station

    st = BaseStage(load_station(ROOT / "configs/station.toml"), SIM_STAGE, "patient")
    now = [0.0]
    link = StageLink(st, SIM_STAGE.link_timeout_s, 1, monotonic=lambda: now[0])

    def req(**kw: object) -> SimStageRequest:
        return SimStageRequest(id="h", stamp_ns=0, seq=0, cmd=SimStageCmd.SERVO, **kw)  # type: ignore[arg-type]

    with pytest.raises(StageError) as ei:
        link.handle(req(target_mm=[0.0, 0.0, 0.0]), 0, 0)
    assert ei.value.code == "bad_request"
    with pytest.raises(StageError) as ei:
        link.handle(req(target_mm=[0.0, 0.0, 500.0], speed_mm_s=10.0), 0, 0)
    assert ei.value.code == "out_of_range" and not st.moving
    amp, w_rad, dt = 5.0, 2 * math.pi * 0.3, 1.0 / 100.0
    errs, prev_v, acc, speeds = [], np.zeros(3), [], []
    for k in range(600):  # 6 s: physics at 100 Hz, the host at 50 Hz
        t = k * dt
        if k % 2 == 0:
            rep = link.handle(req(target_mm=[amp * math.sin(w_rad * t), 0.0, 0.0],
                                  velocity_mm_s=[amp * w_rad * math.cos(w_rad * t), 0.0, 0.0], speed_mm_s=30.0), 0, 0)
            assert rep.moving
        st.step(dt)
        now[0] = t + dt
        assert link.check() is None
        v = st.velocity_world()
        acc.append(np.abs(v - prev_v).max() / dt)
        speeds.append(np.abs(v).max())
        prev_v = v
        if t > 1.0:
            errs.append(st.offset()[0] - amp * math.sin(w_rad * (t + dt)))
    e = np.abs(errs)
    print(f"sim stage servo, 5 mm 0.3 Hz at 50 Hz setpoints: |error| mean {e.mean():.3f} mm, max {e.max():.3f} mm")
    assert e.max() < 0.05
    assert max(speeds) <= 30.0 + 1e-9 and max(acc) <= SIM_STAGE.accel_mm_s2 * (1 + 1e-6)
    with pytest.raises(StageError) as ei:
        st.goto("home")
    assert ei.value.code == "busy"
    # The host falls silent: the link timeout stops the servoing stage, latched.
    t_silent = now[0]
    while st.moving and now[0] < t_silent + 1.0:
        st.step(dt)
        now[0] += dt
        link.check()
    assert not st.moving and link.fault is not None and "link timeout" in link.fault
    assert now[0] - t_silent <= SIM_STAGE.link_timeout_s + 0.05
    with pytest.raises(StageError) as ei:
        link.handle(req(target_mm=[0.0, 0.0, 0.0], speed_mm_s=10.0), 0, 0)
    assert ei.value.code == "fault"


def test_serial_backend_refuses_servo_as_unsupported(tmp_path):
    from services.platform.backends import Refused, Servo
    from services.platform.backends.serial import SerialStageBackend
    from services.platform.config import SerialBackendConfig, StationSpec

    cfg = SerialBackendConfig(port=str(tmp_path / "none"), min_mm=[-10.0] * 3, max_mm=[10.0] * 3,
                              stations=[StationSpec(name="home", position_mm=[0.0, 0.0, 0.0])])
    with pytest.raises(Refused) as ei:
        SerialStageBackend(cfg).send_command(Servo((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 10.0))
    assert ei.value.code == "unsupported" and "servo" in str(ei.value)


def test_client_heartbeat_deadman_stops_a_servo_whose_setpoints_go_on(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        with servo(c, w, session, keys, hold([0.0, 0.0, 1.0]), speed_mm_s=10.0) as (cmd_id, stream, _):
            k = w.n(BaseState)
            w.wait(BaseState, lambda s: s.offset_mm[2] > 0.5, after=k)
            last = c.silence()  # the heartbeat stops; the setpoints go on
            ev = done(w, cmd_id)
            assert ev.reason is DoneReason.DEADMAN and "heartbeat" in ev.detail, ev
            stopped = w.wait(BaseState, lambda s: not s.moving and s.stamp_ns > last, after=k)
            print(f"last heartbeat -> servo at rest {(stopped.stamp_ns - last) / 1e6:.0f} ms: {ev.detail}")
            assert stopped.status is BaseStatus.IDLE and stopped.servo_target_mm is None
            n = w.n(BaseState)
            w.wait(BaseState, lambda s: True, after=n + 5)
            assert stream.sent[-1] > stopped.stamp_ns  # still streaming: the setpoints did not keep it going
            assert not any(s.moving for s in w.since(BaseState, n))


def test_sim_stage_servo_axes_independent_and_a_step_never_overshoots():
    """In-process: one Ruckig per drive axis (a lateral step leaves the axial ramp alone) and the intercept
    (a setpoint step is reached without passing it)."""
    from services.sim.stage_servo import ServoFollower

    def follower() -> ServoFollower:
        return ServoFollower(np.zeros(3), SIM_STAGE.accel_mm_s2, SIM_STAGE.jerk_mm_s3, SIM_STAGE.servo_extrapolate_s,
                             SIM_STAGE.servo_lookahead_s)

    dt = 0.01
    f, axial = follower(), []
    for k in range(300):  # axis 0 ramps at 7 mm/s; at 1 s axis 1 steps 3 mm
        t = k * dt
        if k % 2 == 0:
            f.set_target(np.array([7.0 * t, 3.0 if t >= 1.0 else 0.0, 0.0]), np.array([7.0, 0.0, 0.0]), 30.0)
        f.step(dt)
        if t >= 1.0:
            axial.append(abs(f.pos[0] - 7.0 * (t + dt)))
    assert max(axial) < 1e-3 and f.pos[1] == pytest.approx(3.0, abs=1e-3), (max(axial), f.pos)
    for step in (0.2, 1.0, 3.0):
        f, peak = follower(), 0.0
        for k in range(300):
            if k % 2 == 0:
                f.set_target(np.array([0.0, 0.0, step]), np.zeros(3), 50.0)
            f.step(dt)
            peak = max(peak, f.pos[2])
        assert peak <= step + 1e-9 and f.pos[2] == pytest.approx(step, abs=1e-6) and f.failures == 0
