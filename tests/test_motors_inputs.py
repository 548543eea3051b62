"""Inputs that cannot wedge the motors: bounded numbers and sizes, big requests off the command thread,
acknowledged stops, throttled logs of bad samples (the motors service as a process over Zenoh)."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import zenoh

from services.common.bus import RequestError
from services.common.keys import Keys
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.kinematics import Setpoint
from services.interfaces.motors import (
    MAX_REQUEST_BYTES,
    MAX_TRAJECTORY_POINTS,
    Disable,
    DoneReason,
    Enable,
    EventKind,
    Hold,
    Home,
    MotorReply,
    MotorStatus,
    Move,
    Stop,
    Trajectory,
)
from services.robot_model import model as kin

from .conftest import ROOT
from .test_motors_service import HOME, MODEL, Cmd, Watch, client, motors_config, still_since, target

pytestmark = pytest.mark.integration


def raw_request(session: zenoh.Session, keys: Keys, payload: bytes, timeout: float = 5.0) -> tuple[str, str]:
    """Send raw bytes as a motor command; (error code, message) of the error reply."""
    reps = list(session.get(keys.motors_cmd, payload=payload, timeout=timeout))
    assert len(reps) == 1, reps
    assert reps[0].err is not None, reps[0].ok.payload.to_bytes()[:200] if reps[0].ok else reps
    e = decode(reps[0].err.payload.to_bytes(), ErrorReply)
    return e.error.code, e.error.message


def ready(session: zenoh.Session, keys: Keys, w: Watch, name: str) -> Cmd:
    cmd = Cmd(session, keys, name)
    cmd(Enable)
    cmd(Home)
    w.event(lambda e: e.kind is EventKind.HOMED)
    return cmd


def long_trajectory(n: int, start_t: float = 0.02) -> list[Setpoint]:
    """n setpoints at 50 Hz of a slow joint sweep starting at home (valid against every limit)."""
    s = np.linspace(0.0, 1.0, n)
    alpha = (0.5 - 0.5 * np.cos(np.pi * s))[:, None] * np.array([0.3, -0.2, 0.25, 0.1])[None, :]
    cab = kin.cable_lengths_batch(MODEL, alpha)
    return [Setpoint(t_s=start_t + 0.02 * k, cable_mm=[float(v) for v in cab[k]],
                     alpha_rad=[float(v) for v in alpha[k]]) for k in range(n)]


def test_absurd_numbers_and_sizes_are_refused_cleanly_and_never_latch_a_fault(start_service, session, keys,
                                                                              tmp_path):
    start_service("motors", motors_config(tmp_path))
    w = Watch(session, keys)
    try:
        with client(session, keys, "tester"):
            cmd = ready(session, keys, w, "tester")
            k0 = len(w.states)
            goal = target([0.0, 0.0, 0.0, 1.2])
            head = b'{"cmd":"move","id":"x","stamp_ns":1,"seq":0,"client":"tester","target_mm":' + encode_list(goal)
            cases = {  # field text -> expected code
                b',"speed_mm_s":1e-300}': "invalid_message", b',"speed_mm_s":1e300}': "invalid_message",
                b',"speed_mm_s":NaN}': "malformed", b',"speed_mm_s":Infinity}': "malformed",
                b',"speed_mm_s":1e999}': "invalid_message", b',"speed_mm_s":-5}': "invalid_message",
                b',"speed_mm_s":0}': "invalid_message", b',"duration_s":1e-300}': "invalid_message",
                b',"duration_s":-1}': "invalid_message", b',"duration_s":1e300}': "invalid_message",
            }
            for tail, code in cases.items():
                got, msg = raw_request(session, keys, head + tail)
                assert got == code, (tail, got, msg)
            # The slowest allowed speed over a long cable travel: refused by the duration bound, not planned.
            e = cmd.reject(Move, "bad_request", target_mm=target([1.4, -1.4, 1.4, -1.4]), speed_mm_s=0.01)  # 65 mm
            assert "3600 s limit" in e.message
            # Huge arrays: decoded off the command thread and refused by the length bound (or the size).
            big = b'{"cmd":"move","id":"y","stamp_ns":1,"seq":0,"client":"tester","target_mm":[' + b",".join(
                [b"60.0"] * 200_000) + b"]}"
            assert raw_request(session, keys, big)[0] == "invalid_message"
            pts = long_trajectory(MAX_TRAJECTORY_POINTS + 1)
            code, msg = raw_request(session, keys, encode(Trajectory(
                id="z", stamp_ns=1, seq=0, client="tester", points=pts[:MAX_TRAJECTORY_POINTS])).replace(
                b'"points":[', b'"points":[' + encode(pts[-1]) + b",", 1))
            assert code == "invalid_message" and str(MAX_TRAJECTORY_POINTS) in msg, msg
            huge = b'{"cmd":"stop","id":"h","pad":"' + b"x" * (MAX_REQUEST_BYTES + 10) + b'"}'
            code, msg = raw_request(session, keys, huge)
            assert code == "too_large" and str(len(huge)) in msg and str(MAX_REQUEST_BYTES) in msg, msg
            # Nothing moved, nothing latched; a sound command still works.
            still_since(w, k0)
            assert all(s.status is MotorStatus.IDLE and s.fault is None for s in w.states[k0:])
            rep = cmd(Move, target_mm=target([0.1, 0.0, 0.0, 0.0]), duration_s=0.3)
            assert w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == rep.id).reason is DoneReason.COMPLETED
    finally:
        w.close()


def encode_list(v: list[float]) -> bytes:
    return b"[" + b",".join(repr(float(x)).encode() for x in v) + b"]"


def test_stop_is_acknowledged_with_the_measured_state(start_service, session, keys, tmp_path):
    start_service("motors", motors_config(tmp_path))
    w = Watch(session, keys)
    try:
        with client(session, keys, "acker"):
            cmd = ready(session, keys, w, "acker")
            idle = cmd(Stop)  # nothing moving: held, measured still
            assert idle.status is MotorStatus.IDLE and not idle.moving and not idle.decelerating
            mv = cmd(Move, target_mm=target([0.0, 0.0, 0.0, 1.2]))
            assert mv.status is MotorStatus.MOVING and mv.state_seq is not None
            w.state(lambda s: any(abs(m.velocity_mm_s) > 10.0 for m in s.motors), after=len(w.states))
            t0 = time.monotonic()
            rep = cmd(Stop)
            ack_ms = (time.monotonic() - t0) * 1e3
            print(f"\nstop acknowledged in {ack_ms:.1f} ms (query sent -> reply received)")
            assert rep.status is MotorStatus.MOVING and rep.decelerating and rep.moving
            st = w.state(lambda s: s.seq == rep.state_seq)
            assert st.stamp_ns == rep.measured_ns and st.decelerating
            assert rep.position_steps == [m.position_steps for m in st.motors]
            assert rep.velocity_mm_s == [m.velocity_mm_s for m in st.motors]
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == mv.id)
            assert done.reason is DoneReason.STOPPED
            assert rep.duration_s is not None and done.stamp_ns <= rep.measured_ns + (rep.duration_s + 0.05) * 1e9
            mv2 = cmd(Move, target_mm=HOME)
            w.state(lambda s: s.active_cmd_id == mv2.id, after=len(w.states))
            held = cmd(Hold)
            assert held.status is MotorStatus.IDLE and not held.moving and not held.decelerating
            off = cmd(Disable)
            assert off.status is MotorStatus.DISABLED and not off.moving
    finally:
        w.close()


def test_four_max_size_trajectories_never_delay_a_stop(start_service, session, keys, tmp_path):
    start_service("motors", motors_config(tmp_path))
    w = Watch(session, keys)
    try:
        with client(session, keys, "runner"):
            cmd = ready(session, keys, w, "runner")
            pts = long_trajectory(MAX_TRAJECTORY_POINTS)
            big = [encode(Trajectory(id=f"big{i}", stamp_ns=time.time_ns(), seq=i, client="runner", points=pts))
                   for i in range(4)]
            mv = cmd(Move, target_mm=target([0.0, 0.0, 0.0, 1.2]), duration_s=5.0)
            w.state(lambda s: s.active_cmd_id == mv.id, after=len(w.states))
            k = len(w.states)
            overruns0 = w.states[-1].overruns
            t0 = time.monotonic()
            pending = [session.get(keys.motors_cmd, payload=b, timeout=10.0) for b in big]
            sent_ms = (time.monotonic() - t0) * 1e3
            # The stop goes at real-time priority (as a safety-minded client sends it): it overtakes the
            # trajectories in transit, and still cancels them, since they were stamped before it.
            t1, t1_ns = time.monotonic(), time.time_ns()
            got = list(session.get(keys.motors_cmd, timeout=5.0, priority=zenoh.Priority.REAL_TIME, express=True,
                                   payload=encode(Stop(id="stop", stamp_ns=t1_ns, seq=0, client="runner"))))
            stop_ms = (time.monotonic() - t1) * 1e3
            assert len(got) == 1 and got[0].ok is not None, got
            rep = decode(got[0].ok.payload.to_bytes(), MotorReply)
            assert rep.measured_ns is not None and rep.received_ns is not None
            in_service_ms = (rep.measured_ns - rep.received_ns) * 1e-6  # received -> the cycle applying it
            answers = []
            for h in pending:
                r = list(h)
                assert len(r) == 1
                answers.append(decode(r[0].err.payload.to_bytes(), ErrorReply).error.code if r[0].err else "ok")
            all_ms = (time.monotonic() - t0) * 1e3
            done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == mv.id)
            w.state(lambda s: s.status is MotorStatus.IDLE, after=k)
            with w.cv:
                window = [s for s in w.states[k:]]
            gaps = np.diff([s.stamp_ns for s in window]) * 1e-6
            print(f"\n4 x {len(big[0])} B trajectories sent in {sent_ms:.1f} ms; stop answered in {stop_ms:.1f} ms "
                  f"(in the service: received -> applying cycle {in_service_ms:.1f} ms); "
                  f"all 4 answered after {all_ms:.0f} ms ({answers}); control gaps p50 {np.median(gaps):.1f} ms, "
                  f"max {gaps.max():.1f} ms, overruns +{window[-1].overruns - overruns0}")
            assert len(big[0]) > 1_000_000
            # The service never keeps a stop waiting behind the trajectories: applied within a few cycles of
            # reaching the command thread (the next cycle, plus the GIL hand-overs while the worker decodes;
            # 0-35 ms measured on the loaded 2-core machine). End to end it also includes this busy test
            # process and the transport (10-80 ms measured); it must beat the task runner's 0.25 s retry.
            assert in_service_ms < 60.0
            assert stop_ms < 250.0
            assert rep.decelerating and done.reason is DoneReason.STOPPED
            # None of them started: a move was running, then the stop cancelled whatever came before it.
            assert set(answers) <= {"busy", "cancelled"}, answers
            assert not any(s.active_cmd_id and s.active_cmd_id.startswith("big") for s in w.states[k:])
    finally:
        w.close()


BEATER = textwrap.dedent("""
    import sys, time
    import zenoh
    from services.common.bus import zenoh_config
    from services.common.keys import Keys
    from services.common.messages import encode
    from services.interfaces.safety import Heartbeat
    s = zenoh.open(zenoh_config("configs/zenoh/client.json5", connect=[sys.argv[1]]))
    keys = Keys("swab")
    token = s.liveliness().declare_token(keys.alive(sys.argv[2]))
    pub = s.declare_publisher(keys.safety_heartbeat)
    print("BEATING", flush=True)
    n = 0
    while True:  # every 20 ms until the test kills this process
        pub.put(encode(Heartbeat(stamp_ns=time.time_ns(), seq=n, client=sys.argv[2])))
        n += 1
        time.sleep(0.02)
""")


def test_bad_heartbeats_and_requests_are_logged_throttled_with_a_count(start_service, session, keys, endpoint,
                                                                      tmp_path):
    """With the live client beating from its own process (the flood comes from this one): 10,000 bad
    heartbeats neither stop its motion nor flood the log. The deadman is 0.3 s: a machine loaded far beyond
    its cores can starve even that process for 0.1 s, while handling the flood ahead of the good beats (the
    old inbox design) took 0.5 s."""
    sp = start_service("motors", motors_config(tmp_path, deadman_s=0.3))
    w = Watch(session, keys)
    # stderr apart: the session's INSECURE warning (plain TCP in tests) must not be taken for the first line.
    beater = subprocess.Popen([sys.executable, "-c", BEATER, endpoint, "beater"], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True)
    try:
        assert beater.stdout is not None and beater.stdout.readline().startswith("BEATING")
        cmd = Cmd(session, keys, "beater")
        for _ in range(100):  # until the motors see the beater's token: the `no_client` reply is the wait
            try:
                cmd(Enable)
                cmd(Home)
                break
            except RequestError as exc:
                assert exc.code == "no_client", exc
        w.event(lambda e: e.kind is EventKind.HOMED)
        mv = cmd(Move, target_mm=target([0.0, 0.0, 0.0, 1.2]), duration_s=3.0)
        pub = session.declare_publisher(keys.safety_heartbeat)
        t0 = time.monotonic()
        for i in range(10_000):
            pub.put(b'{"client": 42, "n": %d}' % i)
        outside = list(HOME)
        outside[3] = 500.0
        for _ in range(50):
            cmd.reject(Move, "limit", target_mm=outside)
        flood_s = time.monotonic() - t0
        # The live client's motion went on: its own heartbeats were never stuck behind the flood.
        done = w.event(lambda e: e.kind is EventKind.DONE and e.cmd_id == mv.id, timeout=10.0)
        assert done.reason is DoneReason.COMPLETED, done
        # One more bad beat now and then: once a throttle period has passed it is logged with the total.
        deadline = time.monotonic() + 5.0
        counts: list[int] = []
        while time.monotonic() < deadline and not (counts and counts[-1] > 9_000):
            pub.put(b"not json")
            time.sleep(0.1)
            counts = [int(c) for c in re.findall(r"bad heartbeat ignored \((\d+) so far\)", sp.output())]
        pub.undeclare()
        log = sp.output()
        beat_lines = re.findall(r"bad heartbeat ignored \((\d+) so far\)", log)
        refused = re.findall(r"motor command refused \((\d+) so far\)", log)
        print(f"\n10000+ bad heartbeats + 50 refused commands in {flood_s:.2f} s -> {len(beat_lines)} + "
              f"{len(refused)} log lines; counts {beat_lines} / {refused}; log {len(log)} bytes")
        assert 1 <= len(beat_lines) <= flood_s + 3 and int(beat_lines[-1]) > 9_000
        assert 1 <= len(refused) <= flood_s + 3 + 2
        assert len(log) < 50_000
    finally:
        beater.kill()
        beater.wait()
        w.close()
