"""The motors' reports: the per-cycle MotorState, and a command's reply with that cycle's measurement."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from services.interfaces.motors import MotorReading, MotorReply, MotorState, MotorStatus

if TYPE_CHECKING:
    from .backends import BackendState
    from .controller import Controller


def motor_state(ctl: Controller, stamp_ns: int, seq: int, overruns: int) -> MotorState:
    r = ctl.reading
    m = ctl.motion
    target = m.target_steps if m is not None and ctl.status is MotorStatus.MOVING else list(ctl.hold)
    ref = ctl.prev_setpoint if ctl.prev_setpoint is not None else r.position_steps
    readings = []
    for i, ax in enumerate(ctl.axes):
        sign = ax.direction * ax.mm_per_step
        readings.append(MotorReading(
            name=ax.name, cable=ax.cable, position_steps=r.position_steps[i],
            cable_mm=ax.mm_of(r.position_steps[i]), velocity_mm_s=r.velocity_steps_s[i] * sign,
            target_mm=ax.mm_of(target[i]), following_error_mm=(ref[i] - r.position_steps[i]) * sign,
            setpoint_steps=ctl.setpoint[i] if ctl.setpoint is not None else None,
            target_steps=target[i],
            target_rounding_mm=ctl.target_rounding[i],
        ))
    return MotorState(
        stamp_ns=stamp_ns, seq=seq, status=ctl.status, homed=r.homed, motors=readings,
        active_cmd_id=m.cmd_id if m is not None else None, fault=ctl.fault, enabled=r.enabled,
        active_client=m.client if m is not None else None, estop_ns=ctl.estop_ns,
        rate_hz=ctl.p.rate_hz, overruns=overruns, decelerating=ctl.decelerating,
        client_heard_ns=ctl.client_heard_ns if m is not None else None,
    )


def raw_in_motion(ctl: Controller) -> bool:
    """`in_motion` of the state the controller would report now, without building it."""
    return ctl.status in (MotorStatus.MOVING, MotorStatus.HOMING) or ctl.decelerating or any(
        v != 0.0 for v in ctl.reading.velocity_steps_s)


def raw_key(ctl: Controller) -> tuple[object, ...]:
    """What `rest_key` of the state reported now is made of, without building it: every reading is a function
    of these, so an equal raw key means an equal rest key (a change here that `rest_key` would not see only
    publishes one more state)."""
    r = ctl.reading
    m = ctl.motion
    target = m.target_steps if m is not None and ctl.status is MotorStatus.MOVING else ctl.hold
    return (ctl.status, r.homed, r.enabled, ctl.fault, ctl.estop_ns, m.cmd_id if m is not None else None,
            m.client if m is not None else None, ctl.decelerating, m is None or ctl.client_heard_ns is None,
            tuple(r.position_steps), tuple(r.velocity_steps_s), tuple(target),
            None if ctl.prev_setpoint is None else tuple(ctl.prev_setpoint),
            None if ctl.setpoint is None else tuple(ctl.setpoint), tuple(ctl.target_rounding))


def in_motion(st: MotorState) -> bool:
    """Moving, homing or stopping: every such state is published (the control rate)."""
    return st.status in (MotorStatus.MOVING, MotorStatus.HOMING) or st.decelerating or any(
        m.velocity_mm_s != 0.0 for m in st.motors)


def rest_key(st: MotorState) -> tuple[object, ...]:
    """Everything a state says but its stamp, seq and counters: a change is published at once."""
    return (st.status, st.homed, st.enabled, st.fault, st.estop_ns, st.active_cmd_id, st.active_client,
            st.decelerating, st.client_heard_ns is None, st.motors)


def following_fault(ctl: Controller, r: BackendState) -> str | None:
    """Why it is a fault (or None): a motor lags its previous setpoint by more than the limit.

    A cycle that starts late makes the next one early, and a motor that was given one period for a
    segment is then caught short of it by speed x lateness: so the limit grows by one period of the
    commanded motion (the planned step, not the drive's reported speed, which a catch-up inflates).
    A stall or a step loss exceeds that within a few cycles.
    """
    prev, cur = ctl.prev_setpoint, ctl.setpoint
    assert prev is not None and cur is not None
    # Plain floats, every cycle the drives are commanded: the same IEEE operations as the array form it
    # replaces (the first motor furthest over wins), without building four small arrays (7 -> 2 us a cycle).
    pos = r.position_steps
    worst, i, err, slack = -math.inf, 0, 0.0, 0.0
    for k, m in enumerate(ctl.mps.tolist()):
        e = (prev[k] - pos[k]) * m
        sl = abs(cur[k] - prev[k]) * m
        if abs(e) - sl > worst:
            worst, i, err, slack = abs(e) - sl, k, e, sl
    limit = ctl.p.max_following_error_mm
    if worst <= limit:
        return None
    return (f"following error on {ctl.names[i]}: {err:+.3f} mm exceeds {limit} mm + {slack:.3f} mm "
            "timing slack (stall or step loss)")


def measured(rep: MotorReply, state: MotorState) -> MotorReply:
    """The reply of a command applied in the cycle that produced `state`, carrying what was measured."""
    rep.status = state.status
    rep.state_seq = state.seq
    rep.measured_ns = state.stamp_ns
    rep.position_steps = [m.position_steps for m in state.motors]
    rep.velocity_mm_s = [m.velocity_mm_s for m in state.motors]
    rep.moving = any(m.velocity_mm_s != 0.0 for m in state.motors)
    rep.decelerating = state.decelerating
    return rep
