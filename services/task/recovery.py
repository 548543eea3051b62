"""Leaving a run safely: the withdrawal out of the mouth and the abort, both from the measured state.

Whatever interrupted the run, its stops were acknowledged first, and every retreat starts from what the
devices measured after them (base/state for the stage, kinematics/state for the arm), never from what
was last commanded: an interrupted motion never reached its target.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from services.interfaces import motors as mm
from services.interfaces.platform import BaseStatus

from . import moves as mv
from .context import MOUTH_MARGIN_MM, RunContext
from .ops import Step, StepFailed, Until


def wait_stops(r: RunContext) -> Step:
    """Until every stop the runner sent is acknowledged; an unacknowledged one (the e-stop went out) fails."""
    yield Until(lambda w: r.svc.stops_settled() or None, r.params.timeouts.query_s, "the stops to be acknowledged")
    failed = r.svc.stops_failed()
    if failed:
        raise StepFailed("stop_unacked", f"stop not acknowledged ({'; '.join(failed)}): e-stop published")
    for stamp in r.svc.stop_stamps():
        mv.mark_reply(r, stamp, "stop reply")


def withdraw_move(r: RunContext) -> Step:
    """If the measured stage offset puts the swab inside the mouth, withdraw it slowly to the approach
    point along the measured insertion: the only motion allowed with the swab in the mouth."""
    m, sp = r.mouth, r.params.sample
    if m is None:
        return False
    st = yield from mv.stage_at_rest(r, r.params.timeouts.services_s)
    offset = np.asarray(st.offset_mm, dtype=float)
    depth = m.insertion_mm(offset)
    if st.station != m.station or depth <= -MOUTH_MARGIN_MM:
        r.entered = False
        return False
    back = m.approach_offset - offset
    n = float(np.linalg.norm(back))
    fc = sp.force_control
    # Regulated sampling (a moving head): the first retract_mm at retract_speed_mm_s, faster than the head
    # comes, so that a head swaying toward the robot cannot catch the swab; once that far from where the wall
    # was, no sway or flinch reaches it and the rest goes at withdraw_speed_mm_s (docs/safety.md "Withdrawal").
    fast = min(n, fc.retract_mm) if sp.mode == "regulated" and depth > 0.0 else 0.0
    r.note(f"withdrawing: measured insertion {depth:.1f} mm past the entry; {n:.1f} mm back to the approach "
           f"point at {sp.withdraw_speed_mm_s:g} mm/s" + (f", the first {fast:.1f} at {fc.retract_speed_mm_s:g}"
                                                           if fast > 0.0 else ""))
    if fast > 0.0:
        yield from mv.base(r, "move", delta_mm=back * (fast / n), speed_mm_s=fc.retract_speed_mm_s)
        back = back * (1.0 - fast / n)
    if fast < n:
        yield from mv.base(r, "move", delta_mm=back, speed_mm_s=sp.withdraw_speed_mm_s)
    r.entered = False
    r.note(f"withdrawn: the tool point is {-m.insertion_mm(r.base_offset):.1f} mm in front of the mouth")
    return True


def withdrawing(r: RunContext) -> Step:
    """From fault: the withdrawal alone. The run stays failed (re-arm required) once the swab is out."""
    yield from wait_stops(r)
    yield from withdraw_move(r)


def aborting(r: RunContext, home: Callable[[RunContext], Step]) -> Step:
    """Controlled retreat: withdraw from the mouth if inside, home from the measured arm angles, vent."""
    yield from wait_stops(r)
    if r.mouth is not None and r.base_station == r.mouth.station:
        yield from withdraw_move(r)
    yield from mv.arm_at_rest(r, r.params.timeouts.services_s)
    yield from home(r)
    # Vented at home, not in front of the patient: the swab drops where nobody is.
    yield from mv.suction(r, "vent")


MOTOR_LATCHED = (mm.MotorStatus.ESTOP, mm.MotorStatus.FAULT)
STAGE_LATCHED = (BaseStatus.ESTOP, BaseStatus.FAULT)


def latched(ms: Any, st: Any, su: Any) -> list[str]:
    """The devices whose e-stop or fault latch is set, as `name status` (motors, stage, suction)."""
    out = []
    if ms is not None and ms.status in MOTOR_LATCHED:
        out.append(f"motors {ms.status.value}" + (f" ({ms.fault})" if ms.fault else ""))
    if st is not None and st.status in STAGE_LATCHED:
        out.append(f"stage {st.status.value}" + (f" ({st.fault})" if st.fault else ""))
    if su is not None and su.estop:
        out.append("suction estop")
    return out


def await_unlatched(r: RunContext, why: str, stage: bool) -> Step:  # -> (motor state, stage state | None)
    """After the operator's re-arm: the runner clears nothing (only the operator may, on safety/clear: `swab
    rearm` does it before the runner's rearm); it waits for each device's first unlatched state.

    A device still latched (the operator's clear was refused or never sent) fails the step naming it."""
    r.note(f"checking the device latches: {why}")
    t = r.params.timeouts.services_s
    hint = " (the operator's clear: `swab rearm`)"
    ms = yield from mv.wait_input(r, "motors_hist", "the motors unlatched" + hint, t,
                                  lambda s: s.status not in MOTOR_LATCHED)
    st = None
    if stage:
        st = yield from mv.wait_input(r, "base_hist", "the stage unlatched" + hint, t,
                                      lambda s: s.status not in STAGE_LATCHED)
    yield from mv.wait_input(r, "suction_hist", "the suction unlatched" + hint, t, lambda s: not s.estop)
    return ms, st
