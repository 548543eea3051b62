"""The procedure's steps as coroutines: what each state does, in the order the machine runs them."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.interfaces import motors as mm
from services.interfaces.platform import BaseStatus
from services.interfaces.task import TaskStateName as S

from . import moves as mv
from .contact import sample_regulated
from .context import Mouth, RunContext
from .guarded import guarded_path
from .ops import Step, StepFailed, Until, all_of
from .recovery import aborting, await_unlatched, latched, withdrawing


def preflight(r: RunContext) -> Step:
    """Every required service alive, e-stop clear, motors enabled and homed, stage enabled, suction answering."""
    p = r.params
    need = list(p.required_services)
    yield Until(lambda w: all(s in w.alive for s in need) or None, p.timeouts.services_s,
                f"required services alive ({', '.join(need)})")
    t = p.timeouts.services_s
    ms = yield from mv.wait_input(r, "motors_hist", "a motor state", t)
    stage = "platform" in need
    st = (yield from mv.wait_input(r, "base_hist", "a stage state", t)) if stage else None
    # The newest suction state, without waiting: a latch it misses fails the vent below with `estop`.
    held = latched(ms, st, r.world.suction)
    if r.rearmed is not None:
        # The operator cleared every device (`swab rearm`: safety/clear, then this rearm): their newest
        # states may predate the clear, so wait for unlatched ones; the runner never clears a latch itself.
        ms, st = yield from await_unlatched(r, f"{r.rearmed}; latched: {', '.join(held) or 'none'}", stage)
    elif held or r.world.estop is not None:
        # Code estop: the run goes to fault, where `swab rearm` is the operator's one action.
        raise StepFailed("estop", f"latched: {', '.join(held) or 'e-stop by ' + str(r.world.estop)}: release the "
                         "e-stop, then `swab rearm` (the operator's clear of every latch, then the re-arm)")
    r.latches_handled = True  # from here a latch is a new one: the supervisor faults on it
    if stage:
        assert st is not None
        if st.status == BaseStatus.DISABLED:
            yield from mv.base(r, "enable", motion=False)
    if not ms.enabled:
        yield mv.motors_cmd(r, mm.Enable)
    if not ms.homed:
        yield mv.motors_cmd(r, mm.Home, motion=True)
        ms = yield from mv.wait_input(r, "motors_hist", "homing to finish", p.timeouts.homing_s,
                                      lambda s: s.homed and s.status == mm.MotorStatus.IDLE, after=True)
    kin = yield from mv.wait_input(r, "kin_hist", "the robot's estimated state", p.timeouts.services_s)
    r.alpha_cmd = list(kin.alpha_rad)
    yield from mv.suction(r, "vent")
    yield from mv.wait_input(r, "suction_hist", "a fresh suction reading", p.timeouts.services_s)


def _arrive(r: RunContext, station: str, survey_deg: list[float], swab_held: bool) -> Step:
    """Drive the stage to `station` while the arm takes its survey pose (and the model's tool pose for it
    is fetched): both end where they would one after the other, the camera looks once both are at rest.

    Safe together: a transfer starts where the last step left the tool (out of the holder, the mouth or
    the tube), and a survey move only bends the arm toward its survey pose, never past it."""
    survey = _rad(survey_deg)
    yield from all_of(mv.base(r, "goto", station=station), mv.move_joints(r, survey),
                      mv.tool_pose(r, survey, swab_held))


def _place(r: RunContext, target: np.ndarray, swab_held: bool, speed: float | None = None,
           then: list[tuple[np.ndarray, float]] | None = None) -> Step:
    """Bring the tool point to `target` with a base-stage move; the arm keeps its configuration. `then`:
    the stage path segments that follow (blended with it in one path where the stage can).

    The arm holds the approach orientation (its survey pose) and the stage does the translation: a 4-DOF
    arm cannot hold a position and an approach direction at once, the stage's three axes can.
    """
    T = yield from mv.tool_pose(r, r.alpha_cmd, swab_held)
    first = (target - T[:3, 3], speed or r.params.motion.base_speed_mm_s)
    yield from mv.stage_path(r, [first, *(then or [])])


def _check_axis(r: RunContext, swab_held: bool, want: np.ndarray, what: str, tol_deg: float = 8.0) -> Step:
    T = yield from mv.tool_pose(r, r.alpha_cmd, swab_held)
    err = math.degrees(math.acos(float(np.clip(T[:3, 2] @ want, -1.0, 1.0))))
    if err > tol_deg:
        raise StepFailed("misaligned", f"tool axis {err:.1f} deg from the {what} axis (limit {tol_deg} deg)")
    r.note(f"tool axis {err:.2f} deg from the {what} axis")


def pick_swab(r: RunContext) -> Step:
    p, pk = r.params, r.params.pick
    assert r.slot is not None and r.run_id is not None
    m = p.motion
    yield from _arrive(r, pk.station, pk.survey_alpha_deg, swab_held=False)
    for attempt in range(pk.retries + 1):
        holder = yield from mv.locate(r, pk.object_id)
        handle = mv.at(holder, pk.slots_mm[r.slot])
        axis = holder[:3, 2]  # out of the holder's top face
        yield from _check_axis(r, False, -axis, "holder")
        # To the approach point, then down the holder axis: fast to contact_mm above the handle, then the
        # contact speed onto it (and press_mm past it).
        yield from _place(r, handle + axis * pk.approach_mm, swab_held=False, speed=m.free_speed_mm_s,
                          then=mv.along(-axis, [(pk.approach_mm - pk.contact_mm, m.free_speed_mm_s),
                                                (pk.contact_mm + pk.press_mm, m.slow_speed_mm_s)]))
        yield from mv.suction(r, "on")
        try:
            yield from mv.wait_input(r, "suction_hist", "the suction seal", p.timeouts.seal_s,
                                     lambda s: _sealed(s, pk.seal_kpa))
        except StepFailed as f:
            yield from mv.suction(r, "vent")
            yield from mv.base(r, "move", delta_mm=axis * (pk.approach_mm + pk.press_mm))
            if attempt == pk.retries:
                # That swab will not seal: the next run takes the next slot.
                r.svc.consume_slot(r.slot, "failed")
                raise StepFailed("seal_failed", f"no seal on slot {r.slot} after {pk.retries + 1} grasps "
                                 f"({f.message})") from f
            r.note(f"seal failed, re-grasping (attempt {attempt + 2})")
            continue
        yield from mv.stage_path(r, mv.along(axis, [(pk.sleeve_mm, m.base_speed_mm_s),
                                                    (pk.lift_mm - pk.sleeve_mm, m.free_speed_mm_s)]))
        r.svc.consume_slot(r.slot, "used")  # the swab is out of its sleeve
        yield from mv.wait_input(r, "suction_hist", "the seal to hold after the lift", p.timeouts.seal_s,
                                 lambda s: _sealed(s, pk.seal_kpa))
        return


def go_to_patient(r: RunContext) -> Step:
    sp = r.params.sample
    # The arm straightens toward the mouth while the stage arrives: its reach along the mouth axis only grows
    # to the survey pose's, where the station leaves the tip in front of the bite block (docs/station.md).
    yield from _arrive(r, sp.station, sp.survey_alpha_deg, swab_held=True)
    mouth = yield from mv.locate(r, sp.object_id)
    r.mouth_seen_mm = mouth[:3, 3] + r.base_offset  # station frame: what the force loop follows it from
    entry = mv.at(mouth, sp.entry_mm)
    axis = -mouth[:3, 2]  # into the mouth
    yield from _check_axis(r, True, axis, "mouth")
    yield from _place(r, entry - axis * sp.approach_mm, swab_held=True)
    # From here the swab's place relative to the mouth is the measured stage offset along this axis.
    r.mouth = Mouth(station=sp.station, axis=axis, approach_offset=r.base_offset.copy(), approach_mm=sp.approach_mm)
    r.svc.record_mouth(r.mouth)  # in the ledger: a restarted runner can still withdraw along it
    if sp.confirm:
        r.gate.open()
        r.set_phase("waiting for operator confirmation")
        try:
            yield Until(lambda w: r.gate.confirmed or None, r.params.timeouts.confirm_s, "the operator's confirmation")
        finally:
            r.gate.close()
            r.set_phase("")


def sample(r: RunContext) -> Step:
    """Advance along the mouth axis until the tip force enters the window, then N strokes inside it: the
    guarded insertion and open-loop strokes, or (mode "regulated") the force loop (contact.py)."""
    sp, m = r.params.sample, r.params.motion
    assert r.mouth is not None
    if sp.mode == "regulated":
        return (yield from sample_regulated(r))
    axis = r.mouth.axis
    r.entered = True  # from here on, any abort or fault first withdraws along the mouth axis
    # One guarded path from the approach point: at base_speed_mm_s to `contact_mm` short of the nominal wall,
    # then at the contact speed up to `max_extra_mm` past it; the first force reading at or above the window's
    # floor stops the stage (also during the fast part, should the wall be nearer than nominal).
    limit = sp.nominal_depth_mm + sp.max_extra_mm
    fast = sp.approach_mm + sp.nominal_depth_mm - sp.contact_mm
    slow = limit - r.mouth.insertion_mm(r.base_offset) - fast
    hit = yield from guarded_path(r, mv.along(axis, [(fast, m.base_speed_mm_s), (slow, m.slow_speed_mm_s)]),
                                  "force_hist", lambda f: f.force_n >= sp.force_min_n, "first contact")
    if hit is None:
        raise StepFailed("no_contact", f"no contact within {limit:.0f} mm of the entry")
    r.note(f"contact at {r.mouth.insertion_mm(r.base_offset):.1f} mm past the entry ({hit.force_n:.2f} N)")
    lateral = np.cross(axis, [0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.cross(axis, [1.0, 0.0, 0.0])
    lateral = lateral / np.linalg.norm(lateral)
    for k in range(sp.strokes):
        # A stroke's contact time starts with its motion: the swab rubs the wall while it strokes.
        began_ns = r.mark
        if sp.stroke_mm > 0:
            sign = 1.0 if k % 2 == 0 else -1.0
            yield from mv.base(r, "move", delta_mm=lateral * sign * sp.stroke_mm, speed_mm_s=m.slow_speed_mm_s)
        yield from _dwell_in_window(r, began_ns, sp.dwell_s)
    # An odd number of strokes ends stroke_mm off the axis: the retract's move to the approach point undoes
    # that too (it goes back by the measured offset), leaving the wall at once, so no separate move back.


def retract(r: RunContext) -> Step:
    """Back out along the mouth axis to the approach point (measured, not planned, depth)."""
    if r.entered and r.mouth is not None:
        back = r.mouth.approach_offset - r.base_offset  # undo every stage move since the approach, strokes too
        yield from mv.base(r, "move", delta_mm=back, speed_mm_s=r.params.motion.base_speed_mm_s)
        r.entered = False


def into_tube(r: RunContext) -> Step:
    tp, m = r.params.into_tube, r.params.motion
    assert r.tube is not None
    yield from _arrive(r, tp.station, tp.survey_alpha_deg, swab_held=True)
    rack = yield from mv.locate(r, tp.object_id)
    rim = mv.at(rack, tp.tubes[r.tube])
    up = rack[:3, 2]
    r.rim = (rim, up)
    r.rim_offset = r.base_offset.copy()
    yield from _check_axis(r, True, -up, "tube")
    # To the approach point, then down the tube axis: free above the rim, the contact speed through the rim
    # and for the last settle_mm, base speed for the shaft inside (as in the mouth, short of the wall).
    c = tp.contact_mm
    yield from _place(r, rim + up * tp.approach_mm, swab_held=True, speed=m.free_speed_mm_s,
                      then=mv.along(-up, [(tp.approach_mm - c, m.free_speed_mm_s), (2 * c, m.slow_speed_mm_s),
                                          (tp.depth_mm - c - tp.settle_mm, m.base_speed_mm_s),
                                          (tp.settle_mm, m.slow_speed_mm_s)]))
    r.svc.consume_tube(r.tube)  # the swab is in it: whatever happens next, that tube is used


def break_off(r: RunContext) -> Step:
    """Bend the swab about the rim in small steps until the bending reaction vanishes: the break.

    Each step tilts the tool with the tip section and moves the stage so that the swab still crosses the
    rim at the same point: the swab pivots on the rim. The tilt and the stage's compensation (lasting as long
    as the tilt, `_compensation_speed`) run together, from the model's tool pose of the tilted arm; the next
    step's plan and pose are fetched meanwhile, so a step costs its motion and one fresh force reading.
    """
    bp, tp = r.params.break_off, r.params.into_tube
    peak, bent = 0.0, 0.0
    nxt = _tilted(r.alpha_cmd, bp.step_deg)
    plan, T = yield from all_of(mv.plan_joints(r, r.alpha_cmd, nxt), mv.tool_pose(r, nxt, True))
    while bent < bp.max_bend_deg:
        bent += bp.step_deg
        # The swab's rim crossing lies `depth_mm` up the swab from its tip.
        cross = T[:3, 3] - T[:3, 2] * tp.depth_mm
        rim = mv.still_at(r, r.rim[0], r.rim_offset)
        branches = [mv.follow_plan(r, plan), mv.base(r, "move", delta_mm=rim - cross,
                                                      speed_mm_s=_compensation_speed(r, rim - cross, plan))]
        after = _tilted(nxt, bp.step_deg)
        if bent < bp.max_bend_deg:
            branches += [mv.plan_joints(r, nxt, after), mv.tool_pose(r, after, True)]
        done = yield from all_of(*branches)
        f = abs((yield from _fresh_force(r)))
        peak = max(peak, f)
        if peak > bp.force_drop_n and f < bp.force_drop_n:
            r.note(f"break detected at {bent:.1f} deg: bending reaction {peak:.2f} N -> {f:.2f} N")
            return
        if len(done) == 4:
            plan, T, nxt = done[2], done[3], after
    raise StepFailed("no_break", f"no break detected up to {bp.max_bend_deg:.0f} deg (peak force {peak:.2f} N)")


def release(r: RunContext) -> Step:
    rl = r.params.release
    yield from mv.suction(r, "vent")
    yield from mv.wait_input(r, "suction_hist", "the handle to be released", r.params.timeouts.release_s,
                             lambda s: s.pressure_kpa >= rl.released_kpa and not s.sealed)
    _, up = r.rim
    yield from mv.base(r, "move", delta_mm=up * rl.clear_mm, speed_mm_s=r.params.motion.free_speed_mm_s)


def home(r: RunContext) -> Step:
    # Together: the stage leaves the rack (or wherever an abort left it, out of the mouth) while the arm
    # straightens; in an abort the arm starts from its measured angles (recovery.aborting).
    yield from all_of(mv.base(r, "goto", station=r.params.home_station), mv.move_joints(r, [0.0, 0.0, 0.0, 0.0]))


STEPS = {
    S.PREFLIGHT: preflight, S.PICK_SWAB: pick_swab, S.GO_TO_PATIENT: go_to_patient, S.SAMPLE: sample,
    S.RETRACT: retract, S.INTO_TUBE: into_tube, S.BREAK_OFF: break_off, S.RELEASE: release, S.HOME: home,
    S.ABORTING: lambda r: aborting(r, home), S.WITHDRAWING: withdrawing,
}


def make_step(r: RunContext, state: S) -> Step:
    return STEPS[state](r)


# --- helpers ------------------------------------------------------------------------------------------
def _rad(deg: list[float]) -> list[float]:
    return [math.radians(d) for d in deg]


def _tilted(alpha: list[float], step_deg: float) -> list[float]:
    """`alpha` with the tip section bent `step_deg` further (the break-off's tilt)."""
    out = list(alpha)
    out[3] += math.radians(step_deg)
    return out


def _compensation_speed(r: RunContext, delta_mm: np.ndarray, tilt: Any) -> float:
    """The rim compensation's speed: as long as its tilt takes (together the swab pivots on the rim rather
    than sliding along it, as it did when the tilt came first), within the contact speed and the cap."""
    slow, cap = r.params.motion.slow_speed_mm_s, r.params.break_off.max_compensation_mm_s
    synced = float(np.linalg.norm(delta_mm)) / max(float(tilt.duration_s), 1e-3)
    return min(max(synced, slow), max(cap, slow))


def _sealed(s: Any, seal_kpa: float) -> bool:
    return bool(s.sealed and s.pressure_kpa <= seal_kpa)


def _fresh_force(r: RunContext) -> Step:
    """The first force reading measured after the mark (the move before it has ended), in N."""
    fo = yield from mv.wait_input(r, "force_hist", "a fresh force reading", 1.0, after=True)
    return float(fo.force_n)


def _dwell_in_window(r: RunContext, began_ns: int, dwell_s: float) -> Step:
    """Hold until `dwell_s` after `began_ns` (by the readings' own stamps: a stroke's contact time counts its
    motion), then check the force of the next reading."""
    sp = r.params.sample
    mv.mark(r, began_ns + int(dwell_s * 1e9))
    f = yield from _fresh_force(r)
    if not sp.force_min_n <= f <= sp.force_max_n:
        r.note(f"tip force {f:.2f} N outside the window {sp.force_min_n}-{sp.force_max_n} N")
