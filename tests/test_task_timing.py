"""The procedure's time cuts keep its safety: arm and stage together, fast approaches, contact at contact speed.

In-process on the fake station (tests/task_station.py): the tool point is the stage offset, the handle, the
rim and the mouth sit where the fake's objects put them, and every stage motion is recorded with its
segments and speed caps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.interfaces.kinematics import FkRequest
from services.interfaces.platform import BaseRequest
from services.interfaces.task import Pause, Resume
from services.interfaces.task import TaskStateName as S
from services.task import moves as mv
from services.task.ops import StepFailed, Until, all_of
from services.task.steps import make_step

from .task_station import OBJECTS, R, cmd, make, notes, queries, start, transitions
from .test_task_machine import PARAMS

NOMINAL = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release",
           "home", "done"]


def _run(tmp_path: Path, paths: bool = True):
    r, st = make(tmp_path)
    st.paths = paths
    start(r, st)
    assert st.run(lambda: r.state in (S.DONE, S.FAULT, S.IDLE), 300), transitions(st)
    assert transitions(st) == NOMINAL, (transitions(st), r.last_error)
    return r, st


def _samples(start: np.ndarray, segs: list[tuple[np.ndarray, float]], n: int = 200):
    """(point, unit direction, speed cap) along a motion's segments, n points per segment."""
    p = np.asarray(start, dtype=float)
    for d, v in segs:
        length = float(np.linalg.norm(d))
        if length == 0.0:
            continue
        u = d / length
        for k in range(n + 1):
            yield p + u * length * k / n, u, v
        p = p + d


def _zones() -> dict[str, list[tuple[np.ndarray, float]]]:
    """Per station, the contact points (fake frame) and how near counts as contact."""
    pk, tp = PARAMS.pick, PARAMS.into_tube
    handle = R @ np.asarray(pk.slots_mm[0]) + OBJECTS["swab_holder"]
    rim = R @ np.asarray(tp.tubes["t1"]) + OBJECTS["tube_rack"]
    down = -(R @ np.array([0.0, 0.0, 1.0]))  # into the tube (the rack marker's -z)
    return {"swab_holder": [(handle, pk.contact_mm)],
            "tube_rack": [(rim, tp.contact_mm), (rim + down * tp.depth_mm, tp.settle_mm)]}


@pytest.mark.parametrize("paths", [True, False], ids=["blended-paths", "consecutive-moves"])
def test_contact_is_approached_only_at_the_contact_speed(tmp_path: Path, paths: bool):
    """Every stage motion toward the handle, the tube rim or the tube's depth is at slow_speed_mm_s once it
    is within contact_mm (settle_mm) of it; in the mouth, past nominal depth - contact_mm; near the
    patient nothing above base_speed_mm_s. And the cuts are real: the approaches run faster than that."""
    _, st = _run(tmp_path, paths)
    m, sp = PARAMS.motion, PARAMS.sample
    zones = _zones()
    entry = R @ np.asarray(sp.entry_mm) + OBJECTS["patient"]
    fast_approach = 0
    for state, station, p0, segs in st.base_moves:
        for p, u, v in _samples(p0, segs):
            for point, near in zones.get(station, []):
                to = point - p
                # Down the object's axis (the fake's +z, into the holder and the tube): its placements come
                # from the side, so far that the line passes the handle (the real station leaves the tool
                # just above it); the lift leaves with the handle on the cup.
                if np.linalg.norm(to) < near - 1e-6 and u @ to > 1e-9 and u[2] > 0.999:
                    assert v <= m.slow_speed_mm_s + 1e-9, (state, station, p, point, v)
                elif u @ to > 0 and v > m.base_speed_mm_s:
                    fast_approach += 1
            if station == "patient":
                assert v <= m.base_speed_mm_s + 1e-9, (state, p, v)
                depth = p[2] - entry[2]
                if depth > sp.nominal_depth_mm - sp.contact_mm + 1e-6 and u[2] > 1e-9:
                    assert v <= m.slow_speed_mm_s + 1e-9, (state, depth, v)
    assert fast_approach > 0
    # The withdrawal-free nominal run never needed the withdraw speed; the retract is at base speed at most.
    assert all(v <= m.base_speed_mm_s + 1e-9 for s_, _, _, segs in st.base_moves if s_ == "retract" for _, v in segs)


def test_each_approach_is_one_blended_path(tmp_path: Path):
    """Where the stage blends, a placement and its descent are one path (no stop, no round trip between);
    the contact segment is the last mm at the contact speed."""
    _, st = _run(tmp_path)
    paths = [q.msg(BaseRequest) for q in queries(st, "base/cmd") if q.msg(BaseRequest).cmd.value == "path"]
    pk, m = PARAMS.pick, PARAMS.motion
    descent = paths[0].segments
    assert [s.speed_mm_s for s in descent] == [m.free_speed_mm_s, m.free_speed_mm_s, m.slow_speed_mm_s]
    assert np.linalg.norm(descent[-1].delta_mm) == pytest.approx(pk.contact_mm + pk.press_mm)
    # The descent onto the handle, the lift, the guarded insertion into the mouth, the descent into the tube.
    assert len(paths) == 4
    assert not any("cannot blend" in n for n in notes(st))


def test_a_stage_that_cannot_blend_gets_the_same_segments_as_moves(tmp_path: Path):
    _, st = _run(tmp_path, paths=False)
    assert any("cannot blend paths" in n for n in notes(st))
    sent = [q.msg(BaseRequest).cmd.value for q in queries(st, "base/cmd")]
    assert sent.count("path") == 1  # refused once (nothing moved), then never asked again in the run
    speeds = [segs[0][1] for state, _, _, segs in st.base_moves if state == "pick_swab" and segs]
    m = PARAMS.motion
    assert speeds == [m.free_speed_mm_s, m.free_speed_mm_s, m.slow_speed_mm_s, m.base_speed_mm_s, m.free_speed_mm_s]


def test_arm_and_stage_move_together_where_the_procedure_allows(tmp_path: Path):
    """At each arrival the arm takes its survey pose during the transfer, and in the break-off the tilt and
    the rim compensation run together; never in the mouth (sample, retract)."""
    _, st = _run(tmp_path)
    both = set(st.both_moving)
    for where in [("pick_swab", "swab_holder"), ("go_to_patient", "patient"), ("into_tube", "tube_rack"),
                  ("break_off", "tube_rack"), ("home", "home")]:
        assert where in both, (where, sorted(both))
    assert not {s for s, _ in both} & {"sample", "retract"}


def test_the_model_is_asked_once_per_pose_in_a_run(tmp_path: Path):
    _, st = _run(tmp_path)
    asked = [(tuple(q.msg(FkRequest).alpha_rad), q.msg(FkRequest).swab_held) for q in queries(st, "kinematics/fk")]
    assert asked and len(asked) == len(set(asked)), asked


def test_a_pause_holds_both_motions_of_an_arrival_and_resume_sends_them(tmp_path: Path):
    r, st = make(tmp_path)
    start(r, st)
    assert st.run(lambda: r.state == S.PICK_SWAB, 30)
    assert cmd(r, st, Pause).accepted
    n_base = len(queries(st, "base/cmd"))
    st.run(lambda: False, 3.0)
    # The goto was sent at the step's start; the plan query is not a motion; the trajectory waits.
    held = r.engine.held
    assert held is not None and type(held.msg).__name__ == "Trajectory"
    assert len(queries(st, "base/cmd")) == n_base
    assert cmd(r, st, Resume).accepted
    assert st.run(lambda: r.state in (S.DONE, S.FAULT, S.IDLE), 300)
    assert transitions(st) == NOMINAL, r.last_error


def _with_pick(step):
    def steps(r, state):
        return step(r) if state == S.PICK_SWAB else make_step(r, state)
    return steps


def test_a_failed_branch_ends_the_others_and_the_step(tmp_path: Path):
    """One branch fails while the stage moves in another: the step fails (the runner stops every device),
    the other branch is closed, its reply changes nothing."""
    closed = []

    def waits(r):
        try:
            yield from mv.base(r, "goto", station="swab_holder")
        finally:
            closed.append("goto")

    def fails(r):
        yield Until(lambda w: (w.base is not None and w.base.moving) or None, 5.0, "the stage moving")
        raise StepFailed("misaligned", "a branch failed")

    def step(r):
        yield from all_of(waits(r), fails(r))

    r, st = make(tmp_path, steps=_with_pick(step))
    start(r, st)
    assert st.run(lambda: r.state not in (S.PREFLIGHT, S.PICK_SWAB), 30)
    assert closed == ["goto"]
    assert r.last_error is not None and "a branch failed" in r.last_error
    assert any(q.msg(BaseRequest).cmd.value == "stop" for q in queries(st, "base/cmd"))
    assert st.run(lambda: r.state == S.IDLE, 60), transitions(st)


def test_a_bug_in_a_branch_is_a_safe_stop(tmp_path: Path):
    def buggy(r):
        yield from mv.tool_pose(r, r.alpha_cmd, False)
        raise RuntimeError("bug in a branch")

    def step(r):
        yield from all_of(mv.base(r, "goto", station="swab_holder"), buggy(r))

    r, st = make(tmp_path, steps=_with_pick(step))
    start(r, st)
    assert st.run(lambda: r.state == S.FAULT and r.stops.settled(), 30), transitions(st)
    assert "bug in a branch" in (r.last_error or "")


def test_a_condition_timeout_in_a_branch_fails_the_step(tmp_path: Path):
    def never(r):
        yield Until(lambda w: None, 0.5, "something that never comes")

    def step(r):
        yield from all_of(mv.tool_pose(r, r.alpha_cmd, False), never(r))

    r, st = make(tmp_path, steps=_with_pick(step))
    start(r, st)
    assert st.run(lambda: r.state not in (S.PREFLIGHT, S.PICK_SWAB), 30)
    assert "something that never comes: not within 0.5 s" in (r.last_error or ""), r.last_error


@pytest.mark.parametrize(("table", "key", "value", "words"), [
    ("pick", "contact_mm", 40.0, "pick.contact_mm 40.0 is beyond approach_mm 30.0"),
    ("pick", "sleeve_mm", 130.0, "pick.sleeve_mm 130.0 is beyond lift_mm 120.0"),
    ("into_tube", "settle_mm", 90.0, "into_tube.contact_mm + settle_mm 95.0 is beyond depth_mm 88.0"),
    ("motion", "slow_speed_mm_s", 30.0, "slow_speed_mm_s 30.0 is above base_speed_mm_s 20.0"),
])
def test_contact_zones_and_speeds_that_cannot_hold_are_refused(tmp_path: Path, table, key, value, words):
    """A contact zone longer than its move, or a contact speed above the others, is a config error that
    names it: a run never starts with a contact segment it cannot keep."""
    import tomllib

    import tomli_w

    from services.common.config import ConfigError
    from services.task.config import load_procedure

    from .conftest import ROOT

    data = tomllib.loads((ROOT / "configs/procedure.toml").read_text())
    data[table][key] = value
    (tmp_path / "p.toml").write_text(tomli_w.dumps(data))
    with pytest.raises(ConfigError, match=words.replace("+", r"\+")):
        load_procedure(str(tmp_path / "p.toml"))


def test_the_guarded_insertion_stops_at_first_contact(tmp_path: Path):
    """One guarded path into the mouth (base speed, then the contact speed near the wall), stopped by the first
    force reading in the window: an acknowledged stop in `sample`, the swab just past first contact."""
    _r, st = _run(tmp_path)
    sp, m = PARAMS.sample, PARAMS.motion
    sent = [q.msg(BaseRequest) for q in queries(st, "base/cmd")]
    (i,) = [k for k, c in enumerate(sent) if c.cmd.value == "path"
            and [s.speed_mm_s for s in c.segments] == [m.base_speed_mm_s, m.slow_speed_mm_s]]
    length = sum(float(np.linalg.norm(s.delta_mm)) for s in sent[i].segments)
    assert length == pytest.approx(sp.approach_mm + sp.nominal_depth_mm + sp.max_extra_mm)
    assert sent[i + 1].cmd.value == "stop"  # the guard's stop follows the path at once
    (note,) = [n for n in notes(st) if "contact at" in n]
    depth = float(note.split("contact at ")[1].split(" mm")[0])
    first = st.wall_mm + sp.force_min_n / st.k_n_per_mm  # where the force reaches the window's floor
    assert first - 1e-6 <= depth <= first + m.slow_speed_mm_s * 0.1, (depth, first)


def test_no_contact_within_the_limit_fails_without_passing_it(tmp_path: Path):
    r, st = make(tmp_path)
    sp = PARAMS.sample
    st.wall_mm = 200.0  # nothing to meet
    start(r, st)
    depths: list[float] = []

    def ended() -> bool:
        if r.state == S.SAMPLE:
            depths.append(st.depth_mm())
        return r.state in (S.DONE, S.FAULT, S.IDLE)
    assert st.run(ended, 300), transitions(st)
    assert "no_contact" in (r.last_error or ""), r.last_error
    assert transitions(st)[:5] == [*NOMINAL[:3], "sample", "aborting"], transitions(st)
    assert sp.nominal_depth_mm < max(depths) <= sp.nominal_depth_mm + sp.max_extra_mm + 1e-6, max(depths)


def test_a_strokes_dwell_counts_from_the_stroke_start(tmp_path: Path):
    """The swab rubs the wall while it strokes: each stroke's contact time (dwell_s) starts with its motion,
    so one stroke follows the previous one dwell_s later (by the commands' own stamps), not dwell_s after it ended."""
    _, st = _run(tmp_path)
    sp, m = PARAMS.sample, PARAMS.motion
    strokes = [c for c in (q.msg(BaseRequest) for q in queries(st, "base/cmd"))
               if c.cmd.value == "move" and c.speed_mm_s == m.slow_speed_mm_s
               and c.delta_mm is not None and np.linalg.norm(c.delta_mm) == pytest.approx(sp.stroke_mm)]
    assert len(strokes) == sp.strokes
    gaps = np.diff([c.stamp_ns for c in strokes]) / 1e9
    stroke_s = sp.stroke_mm / m.slow_speed_mm_s
    assert np.all(gaps >= sp.dwell_s - 1e-3) and np.all(gaps < sp.dwell_s + stroke_s / 2), gaps
