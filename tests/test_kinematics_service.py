"""The kinematics service in its own process, queried over Zenoh on loopback, bad inputs included."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.common.bus import RequestError, request
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.kinematics import (
    FkReply,
    FkRequest,
    IkReply,
    IkRequest,
    KinematicsState,
    PlanMode,
    PlanReply,
    PlanRequest,
)
from services.interfaces.motors import MotorReading, MotorState, MotorStatus
from services.robot_model import model as m
from services.robot_model.robot import load_model

from .conftest import ROOT

pytestmark = pytest.mark.integration

MODEL = load_model(ROOT / "configs/robot.toml")
ALPHA = [0.3, -0.5, 0.7, 0.2]


def _fk(session: zenoh.Session, keys, **kw) -> FkReply:
    return request(session, keys.kinematics_fk, FkRequest(id="fk-1", stamp_ns=1, seq=0, **kw), FkReply)


def _raw(session: zenoh.Session, key: str, payload: bytes) -> ErrorReply:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1, replies
    assert replies[0].err is not None, "expected an error reply"
    return decode(replies[0].err.payload.to_bytes(), ErrorReply)


def test_fk_ik_plan_and_bad_inputs(start_service, session, keys):
    start_service("kinematics")

    # FK from angles equals the library, and FK from the resulting cables returns the same angles.
    rep = _fk(session, keys, alpha_rad=ALPHA)
    assert rep.id == "fk-1"
    np.testing.assert_allclose(np.reshape(rep.tip_pose, (4, 4)), m.fk(MODEL, ALPHA), atol=1e-9)
    np.testing.assert_allclose(rep.cable_mm, m.cable_lengths(MODEL, ALPHA), atol=1e-9)
    back = _fk(session, keys, cable_mm=rep.cable_mm)
    np.testing.assert_allclose(back.alpha_rad, ALPHA, atol=1e-9)
    assert len(back.backbone_mm) == rep.section_end_index[-1] + 1

    # IK to the tool point of a known configuration reaches it.
    target = m.tool_pose(MODEL, ALPHA)[:3, 3].tolist()
    ik = request(session, keys.kinematics_ik,
                 IkRequest(id="ik-1", stamp_ns=1, seq=1, target_mm=target, alpha0_rad=[0.2, -0.4, 0.6, 0.1]),
                 IkReply)
    assert ik.id == "ik-1"
    assert ik.position_residual_mm < 1e-6
    np.testing.assert_allclose(m.tool_pose(MODEL, ik.alpha_rad)[:3, 3], target, atol=1e-6)

    # An unreachable target is an error naming it, with the nearest reachable point.
    with pytest.raises(RequestError) as ei:
        request(session, keys.kinematics_ik, IkRequest(id="ik-2", stamp_ns=1, seq=2, target_mm=[0, 0, 900]),
                IkReply)
    assert ei.value.code == "unreachable" and ei.value.rid == "ik-2"
    assert "nearest reachable" in ei.value.message

    # A joint plan: starts at the start, ends at the target, setpoints at the requested rate.
    plan = request(session, keys.kinematics_plan, PlanRequest(
        id="p-1", stamp_ns=1, seq=3, mode=PlanMode.JOINT, start_alpha_rad=[0, 0, 0, 0],
        target_alpha_rad=ALPHA, rate_hz=50.0), PlanReply, timeout_s=10)
    assert plan.id == "p-1"
    np.testing.assert_allclose(plan.points[0].alpha_rad, [0, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(plan.points[-1].alpha_rad, ALPHA, atol=1e-9)
    dt = np.diff([p.t_s for p in plan.points])
    np.testing.assert_allclose(dt, 1 / 50.0, atol=1e-6)
    # A cartesian plan from there to a nearby point.
    goal = (np.array(target) + np.array([5.0, 0.0, -3.0])).tolist()
    cplan = request(session, keys.kinematics_plan, PlanRequest(
        id="p-2", stamp_ns=1, seq=4, mode=PlanMode.CARTESIAN, start_alpha_rad=ALPHA, target_mm=goal,
        max_speed_mm_s=20.0), PlanReply, timeout_s=20)
    end = m.tool_pose(MODEL, cplan.points[-1].alpha_rad)[:3, 3]
    np.testing.assert_allclose(end, goal, atol=1e-3)
    with pytest.raises(RequestError) as ei:
        request(session, keys.kinematics_plan, PlanRequest(
            id="p-3", stamp_ns=1, seq=5, mode=PlanMode.CARTESIAN, start_alpha_rad=ALPHA,
            target_mm=[0, 0, 900]), PlanReply, timeout_s=20)
    assert ei.value.code in ("plan_failed", "unreachable") and ei.value.rid == "p-3"

    # Bad inputs: each gets an error reply that names the problem and echoes the id when there is one.
    e = _raw(session, keys.kinematics_fk, b"{not json")
    assert e.error.code == "malformed" and e.id is None
    e = _raw(session, keys.kinematics_fk, b'{"id":"b1","stamp_ns":1,"seq":0,"alpha_rad":[0,0,0,0],"bogus":1}')
    assert e.error.code == "invalid_message" and e.id == "b1" and "bogus" in e.error.message
    e = _raw(session, keys.kinematics_fk, b'{"id":"b2","stamp_ns":1,"seq":0,"alpha_rad":[0,1e999,0,0]}')
    assert e.id == "b2" and "alpha_rad" in e.error.message
    e = _raw(session, keys.kinematics_fk, encode(FkRequest(id="b3", stamp_ns=1, seq=0, alpha_rad=[0, 2.0, 0, 0])))
    assert e.error.code == "out_of_range" and e.id == "b3"
    bad_cables = list(rep.cable_mm)
    bad_cables[0] += 5.0  # section 1's pair no longer agrees on one configuration
    e = _raw(session, keys.kinematics_fk, encode(FkRequest(id="b4", stamp_ns=1, seq=0, cable_mm=bad_cables)))
    assert e.error.code == "inconsistent_cables" and e.id == "b4"
    e = _raw(session, keys.kinematics_fk, encode(FkRequest(id="b5", stamp_ns=1, seq=0)))
    assert e.error.code == "bad_request"

    # ...and the service keeps serving.
    assert _fk(session, keys, alpha_rad=[0, 0, 0, 0]).tip_pose[11] == pytest.approx(
        float(np.sum(MODEL.S) + np.sum(MODEL.d)))


def _motor_state(cables: list[float], seq: int, stamp_ns: int) -> MotorState:
    readings = [
        MotorReading(name=f"m{i}", cable=f"c{i + 1}", position_steps=0, cable_mm=c, velocity_mm_s=0.0,
                     target_mm=c, following_error_mm=0.0)
        for i, c in enumerate(cables)
    ]
    return MotorState(stamp_ns=stamp_ns, seq=seq, status=MotorStatus.IDLE, homed=True, motors=readings)


def test_state_follows_motor_states(start_service, session, keys):
    start_service("kinematics")
    got: list[KinematicsState] = []
    ev = threading.Event()

    def on_state(s: zenoh.Sample) -> None:
        got.append(decode(s.payload.to_bytes(), KinematicsState))
        ev.set()

    sub = session.declare_subscriber(keys.kinematics_state, on_state)
    pub = session.declare_publisher(keys.motors_state)
    try:
        cables = m.cable_lengths(MODEL, ALPHA).tolist()
        # An inconsistent state first: it must not produce a robot state.
        bad = list(cables)
        bad[2] += 4.0
        pub.put(encode(_motor_state(bad, 0, 1000)))
        pub.put(b"garbage")
        # Re-publish until the first good state arrives: the subscription may take a moment to route.
        for k in range(50):
            pub.put(encode(_motor_state(cables, k + 1, 2000 + k)))
            if ev.wait(0.2):
                break
        assert got, "no kinematics state for a valid motor state"
        st = got[0]
        assert st.stamp_ns >= 2000  # the source stamp of the motor state, not the bad one (1000)
        np.testing.assert_allclose(st.alpha_rad, ALPHA, atol=1e-9)
        np.testing.assert_allclose(np.reshape(st.tip_pose, (4, 4)), m.fk(MODEL, ALPHA), atol=1e-9)
        assert math.isclose(st.cable_residual_mm, 0.0, abs_tol=1e-9)
    finally:
        sub.undeclare()
        pub.undeclare()


def test_repeated_motor_states_reuse_the_state_and_unwatched_ones_are_caught_up(start_service, session, keys):
    """A motor set at rest repeats its lengths: every motor state still gets its own kinematics state (its stamp
    and source seq), equal to the first in everything else; after a time with nobody subscribed, the first
    state for the new lengths is computed from them."""
    start_service("kinematics")
    got: list[KinematicsState] = []
    cv = threading.Condition()

    def on_state(s: zenoh.Sample) -> None:
        with cv:
            got.append(decode(s.payload.to_bytes(), KinematicsState))
            cv.notify_all()

    def until(pred, what: str) -> None:
        with cv:
            assert cv.wait_for(pred, 10.0), what

    pub = session.declare_publisher(keys.motors_state)
    sub = session.declare_subscriber(keys.kinematics_state, on_state)
    try:
        cables = m.cable_lengths(MODEL, ALPHA).tolist()
        for k in range(50):  # until the subscription is routed
            pub.put(encode(_motor_state(cables, k, 1000 + k)))
            with cv:
                if cv.wait_for(lambda: got, 0.2):
                    break
        n = len(got)
        for k in range(5):
            pub.put(encode(_motor_state(cables, 100 + k, 5000 + k)))
        until(lambda: len(got) >= n + 5, "a state per repeated motor state")
        first, rest = got[0], [s for s in got if s.source_seq >= 100]
        assert [s.source_seq for s in rest] == [100, 101, 102, 103, 104]
        assert [s.stamp_ns for s in rest] == [5000, 5001, 5002, 5003, 5004]
        assert len({s.seq for s in got}) == len(got)
        for s in rest:
            assert (s.alpha_rad, s.tip_pose, s.tool_pose, s.backbone_mm) == \
                (first.alpha_rad, first.tip_pose, first.tool_pose, first.backbone_mm)
    finally:
        sub.undeclare()
    other = [0.1, 0.2, -0.3, 0.4]
    for k in range(5):  # nobody subscribed: nothing to compute
        pub.put(encode(_motor_state(m.cable_lengths(MODEL, other).tolist(), 200 + k, 6000 + k)))
    got.clear()
    sub = session.declare_subscriber(keys.kinematics_state, on_state)
    try:
        third = [-0.2, 0.3, 0.1, -0.4]
        for k in range(50):
            pub.put(encode(_motor_state(m.cable_lengths(MODEL, third).tolist(), 300 + k, 7000 + k)))
            with cv:
                # The newest unwatched state (204) may be caught up first, as the subscription appears.
                if cv.wait_for(lambda: any(s.source_seq >= 300 for s in got), 0.2):
                    break
        fresh = [s for s in got if s.source_seq >= 300]
        assert fresh and all(s.source_seq in (204, *range(300, 350)) for s in got), [s.source_seq for s in got]
        np.testing.assert_allclose(fresh[0].alpha_rad, third, atol=1e-9)
    finally:
        sub.undeclare()
        pub.undeclare()


def test_trim_hands_freed_heap_pages_back():
    """services/common/memory.trim (what the service calls after answering queries): on glibc, the pages of
    freed MB-sized temporaries that stayed in the heap are returned, so the resident size falls back."""
    from services.common import memory

    def private_dirty_kb() -> int:
        for line in Path("/proc/self/smaps_rollup").read_text().splitlines():
            if line.startswith("Private_Dirty:"):
                return int(line.split()[1])
        raise AssertionError("no Private_Dirty in smaps_rollup")

    if not memory.trim():
        pytest.skip("no malloc_trim in this C library")
    # Arrays below the mmap threshold, freed under one still alive above them: the heap cannot shrink by
    # itself (only from its top), so their pages stay resident until trimmed.
    temporaries = [np.ones(8_000) for _ in range(4_000)]  # ~256 MB in 64 kB blocks
    pinned = np.ones(8_000)
    del temporaries
    before = private_dirty_kb()
    assert memory.trim()
    assert private_dirty_kb() < before - 100_000, (before, private_dirty_kb())
    del pinned
