"""kinematics/plan over Zenoh: blended via points, the motors' cable limits kept, bad requests refused by name."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh

from services.common.bus import RequestError, request
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.kinematics import PlanMode, PlanReply, PlanRequest

pytestmark = pytest.mark.integration

VIA = [[0.1, 0.1, 0.0, 0.2], [0.2, 0.25, -0.1, 0.5]]
TARGET = [0.3, 0.4, -0.2, 0.8]


def _plan(session: zenoh.Session, keys, rid: str, **kw) -> PlanReply:
    return request(session, keys.kinematics_plan, PlanRequest(id=rid, stamp_ns=1, seq=0, mode=PlanMode.JOINT,
                                                              start_alpha_rad=[0, 0, 0, 0], **kw), PlanReply,
                   timeout_s=10)


def _refused(session: zenoh.Session, keys, payload: bytes) -> ErrorReply:
    replies = list(session.get(keys.kinematics_plan, payload=payload, timeout=10.0))
    assert len(replies) == 1 and replies[0].err is not None, replies
    return decode(replies[0].err.payload.to_bytes(), ErrorReply)


def test_blended_plans_cable_limits_and_bad_requests(start_service, session, keys):
    start_service("kinematics")

    # Through two via points without stopping: faster than stop-and-go, at each via at its time.
    p = _plan(session, keys, "v-1", target_alpha_rad=TARGET, via_alpha_rad=VIA, max_speed_rad_s=0.6,
              max_accel_rad_s2=1.5)
    stop = _plan(session, keys, "v-2", target_alpha_rad=TARGET, via_alpha_rad=VIA, blend=False,
                 max_speed_rad_s=0.6, max_accel_rad_s2=1.5)
    assert len(p.via_t_s) == 2 and p.duration_s < stop.duration_s
    np.testing.assert_allclose(p.points[-1].alpha_rad, TARGET, atol=1e-12)
    for t, via in zip(p.via_t_s, VIA, strict=True):
        k = round(t * p.rate_hz)
        assert np.abs(np.array(p.points[k].alpha_rad) - via).max() < 0.6 / p.rate_hz
        step = np.abs(np.array(p.points[k + 1].alpha_rad) - p.points[k - 1].alpha_rad).max()
        assert step > 0.05 / p.rate_hz, "at rest at a via"

    # Angle limits far beyond what the cables allow: scaled down until every cable is within 40 mm/s
    # (configs/motors.toml), the motors' own trajectory check then accepts it.
    fast = _plan(session, keys, "f-1", target_alpha_rad=[1.2, -1.2, 1.2, -1.2], max_speed_rad_s=10.0,
                 max_accel_rad_s2=100.0, max_jerk_rad_s3=5000.0)
    assert fast.limit_scale < 1.0 and fast.max_cable_speed_mm_s <= 40.0

    # Bad requests: each refused naming the problem, no plan.
    with pytest.raises(RequestError) as ei:
        _plan(session, keys, "b-1", target_alpha_rad=TARGET, via_alpha_rad=[[0.0, 1.75, 0.0, 0.0]])
    assert ei.value.code == "plan_failed" and "via 0: section s2" in ei.value.message
    with pytest.raises(RequestError) as ei:
        request(session, keys.kinematics_plan, PlanRequest(
            id="b-2", stamp_ns=1, seq=0, mode=PlanMode.CARTESIAN, target_mm=[0, 0, 250], via_alpha_rad=VIA),
            PlanReply, timeout_s=10)
    assert ei.value.code == "bad_request" and "joint plans only" in ei.value.message
    good = encode(PlanRequest(id="b-3", stamp_ns=1, seq=0, mode=PlanMode.JOINT, target_alpha_rad=TARGET))
    e = _refused(session, keys, good.replace(b'"target_alpha_rad":[0.3', b'"target_alpha_rad":[1e999'))
    assert e.id == "b-3" and e.error.code == "invalid_message" and "target_alpha_rad" in e.error.message
    too_many = good.replace(b'"blend":true', b'"blend":true,"via_alpha_rad":' + str([[0.0] * 4] * 17).encode())
    e = _refused(session, keys, too_many)
    assert e.error.code == "invalid_message" and "via_alpha_rad" in e.error.message
    e = _refused(session, keys, good.replace(b'"max_jerk_rad_s3":50.0', b'"max_jerk_rad_s3":0.0'))
    assert e.error.code == "invalid_message" and "max_jerk_rad_s3" in e.error.message
