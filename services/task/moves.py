"""Motion and tool primitives as step coroutines: plan + trajectory, base-stage moves, suction, locate."""

from __future__ import annotations

from typing import Any

import numpy as np

from services.interfaces import motors as mm
from services.interfaces import toolhead as vm
from services.interfaces.kinematics import FkReply, FkRequest, PlanMode, PlanReply, PlanRequest
from services.interfaces.platform import MAX_SEGMENTS, MIN_SEGMENT_MM, BaseCmd, BaseReply, BaseRequest, BaseSegment

from .context import RunContext
from .ops import Query, Step, StepFailed, Until
from .world import Scan

CLIENT = "task"
# A motion ended by the device's own latch is that latch, not a failed step (the runner faults at once).
DEVICE_CODES = {"estop": "estop", "fault": "device_fault"}


def header(r: RunContext) -> dict[str, Any]:
    return {"id": r.next_id(), "stamp_ns": r.world.now_ns(), "seq": 0}


def motors_cmd(r: RunContext, cls: type, motion: bool = False, **kw: Any) -> Query:
    return Query(r.keys.motors_cmd, cls(**header(r), client=CLIENT, **kw), mm.MotorReply,
                 r.params.timeouts.query_s, motion=motion)


def follow_plan(r: RunContext, plan: PlanReply) -> Step:
    """Send a plan's setpoints as one trajectory and wait for its `done` event."""
    q = motors_cmd(r, mm.Trajectory, motion=True, points=plan.points)
    cmd_id = q.msg.id  # type: ignore[attr-defined]
    yield q
    ev = yield Until(lambda w: w.done_event(cmd_id), plan.duration_s + r.params.motion.margin_s,
                     f"motion {cmd_id} to finish")
    mark(r, ev.stamp_ns)
    if ev.reason != mm.DoneReason.COMPLETED:
        raise StepFailed(DEVICE_CODES.get(str(ev.reason), "motion_interrupted"),
                         f"motion {cmd_id} ended: {ev.reason} {ev.detail}".strip())
    r.alpha_cmd = list(plan.points[-1].alpha_rad)


def tool_pose(r: RunContext, alpha: list[float], swab_held: bool) -> Step:
    """The model's tool pose (base frame) for `alpha`: where the tool is when the arm is there.

    Asked once per run and configuration: the model does not change within a run, and the same survey
    pose is checked and then used for the placement."""
    key = (tuple(float(a) for a in alpha), swab_held)
    T = r.fk_cache.get(key)
    if T is None:
        rep = yield Query(r.keys.kinematics_fk, FkRequest(**header(r), alpha_rad=list(alpha), swab_held=swab_held),
                          FkReply, r.params.timeouts.query_s)
        T = r.fk_cache[key] = np.reshape(rep.tool_pose, (4, 4))
    return T.copy()


def plan_joints(r: RunContext, start: list[float], alpha: list[float]) -> Step:
    """A joint-space plan from `start` to `alpha` (the kinematics service's), not sent anywhere yet."""
    m = r.params.motion
    plan: PlanReply = yield Query(r.keys.kinematics_plan, PlanRequest(
        **header(r), mode=PlanMode.JOINT, start_alpha_rad=list(start), target_alpha_rad=list(alpha),
        max_speed_rad_s=m.joint_speed_rad_s, max_accel_rad_s2=m.joint_accel_rad_s2, rate_hz=m.rate_hz),
        PlanReply, r.params.timeouts.query_s)
    return plan


def move_joints(r: RunContext, alpha: list[float]) -> Step:
    """A joint-space move from `alpha_cmd`: the end of the last completed plan, or the measured angles
    (`arm_at_rest`) after anything interrupted the arm."""
    plan = yield from plan_joints(r, r.alpha_cmd, alpha)
    yield from follow_plan(r, plan)


def stage_path(r: RunContext, segments: list[tuple[np.ndarray, float]]) -> Step:
    """Stage motion through consecutive relative moves (delta mm along the robot base axes, speed cap mm/s),
    e.g. a fast approach, then the contact speed only where contact can happen.

    One blended `path` (the stage never exceeds a segment's speed inside it, and enters a slower one at
    that one's speed at most), or consecutive moves where the stage cannot blend (`unsupported`: nothing
    moved). Segments shorter than the stage's resolution are dropped."""
    segs = [(np.asarray(d, dtype=float), float(v)) for d, v in segments
            if float(np.linalg.norm(d)) >= MIN_SEGMENT_MM]
    if not segs:
        return None
    if len(segs) > 1 and r.stage_paths:
        req = BaseRequest(**header(r), cmd=BaseCmd.PATH, client=CLIENT, wait=True, segments=[
            BaseSegment(delta_mm=[float(x) for x in d], speed_mm_s=v) for d, v in segs[:MAX_SEGMENTS]])
        try:
            rep = yield from _base_query(r, req, motion=True)
        except StepFailed as f:
            if f.code != "unsupported":
                raise
            r.stage_paths = False
            r.note(f"the stage cannot blend paths ({f.message}): consecutive moves instead")
        else:
            if len(segs) <= MAX_SEGMENTS:
                return rep
            segs = segs[MAX_SEGMENTS:]
    for d, v in segs:
        rep = yield from base(r, "move", delta_mm=d, speed_mm_s=v)
    return rep


def along(direction: np.ndarray, segments: list[tuple[float, float]]) -> list[tuple[np.ndarray, float]]:
    """(length mm, speed) segments along one unit `direction` as `stage_path` segments."""
    return [(np.asarray(direction, dtype=float) * length, speed) for length, speed in segments]


def base(r: RunContext, cmd: str, station: str | None = None, delta_mm: np.ndarray | None = None,
         speed_mm_s: float | None = None, motion: bool = True) -> Step:
    """A base-stage command, replied to when the stage has stopped; a motion that does not arrive fails."""
    req = BaseRequest(**header(r), cmd=BaseCmd(cmd), client=CLIENT, station=station,
                      delta_mm=None if delta_mm is None else [float(v) for v in delta_mm],
                      speed_mm_s=speed_mm_s, wait=motion)
    return (yield from _base_query(r, req, motion))


def _base_query(r: RunContext, req: BaseRequest, motion: bool) -> Step:
    rep: BaseReply = yield Query(r.keys.base_cmd, req, BaseReply, r.params.timeouts.base_s, motion=motion)
    return apply_base_reply(r, rep, req.cmd.value, motion)


def apply_base_reply(r: RunContext, rep: BaseReply, cmd: str, motion: bool) -> BaseReply:
    """Take in a stage reply (where the stage is, the mark); a motion that did not arrive fails the step."""
    # Where the stage is, also after an interrupted move: a retract must know how deep it really went.
    r.base_station = rep.station
    r.base_offset = np.asarray(rep.offset_mm, dtype=float)
    r.base_stamp_ns = rep.stamp_ns
    mark_reply(r, rep.stamp_ns, "base reply")
    if motion and rep.result != "arrived":
        code = DEVICE_CODES.get(rep.status.value) or DEVICE_CODES.get(str(rep.reason), "base_interrupted")
        raise StepFailed(code, f"base {cmd} ended {rep.result} ({rep.reason or rep.fault or ''})")
    return rep


def suction(r: RunContext, cmd: str) -> Step:
    req = vm.SuctionCommand(**header(r), cmd=vm.SuctionCmd(cmd), client=CLIENT)
    rep = yield Query(r.keys.tool_suction_cmd, req, vm.SuctionReply, r.params.timeouts.query_s)
    mark_reply(r, rep.stamp_ns, "suction reply")
    return rep


def mark(r: RunContext, stamp_ns: int) -> None:
    """Advance the steps' deterministic time to `stamp_ns` (a reply's or an input's own stamp)."""
    r.mark = max(r.mark, stamp_ns)


def mark_reply(r: RunContext, stamp_ns: int, what: str) -> None:
    """A reply's stamp as the mark, once it passed the stamp window (inputs already did)."""
    r.check_stamp(stamp_ns, what)
    mark(r, stamp_ns)


def wait_input(r: RunContext, hist: str, what: str, timeout_s: float, pred: Any = lambda _x: True,
               after: bool = False) -> Step:
    """The first input of `hist` stamped at or after the mark (strictly after with `after`) that satisfies
    `pred`, within `timeout_s` of the mark; the mark moves to its stamp."""
    since = r.mark + (1 if after else 0)
    until = since + int(timeout_s * 1e9)
    scan = Scan(since, until, lambda m: m.stamp_ns, pred)
    x = yield Until(lambda w: scan(getattr(w, hist)), timeout_s, what)
    mark(r, x.stamp_ns)
    return x


def arm_at_rest(r: RunContext, timeout_s: float) -> Step:
    """The arm's measured angles once it is at rest (after the mark): the start of any retreat plan.

    The first motor state after the mark with no motion running, then the kinematics state computed
    from it (same stamp): never the commanded angles, which an interrupted trajectory never reached.
    """
    ms = yield from wait_input(r, "motors_hist", "the arm at rest", timeout_s, _arm_still)
    kin = yield from wait_input(r, "kin_hist", "the arm's measured angles", timeout_s)
    r.alpha_cmd = list(kin.alpha_rad)
    return ms


def stage_at_rest(r: RunContext, timeout_s: float) -> Step:
    """The stage's measured state once it is at rest (after the mark), from base/state."""
    st = yield from wait_input(r, "base_hist", "the stage at rest", timeout_s, lambda s: not s.moving)
    r.base_station = st.station
    r.base_offset = np.asarray(st.offset_mm, dtype=float)
    r.base_stamp_ns = st.stamp_ns
    return st


def _arm_still(s: mm.MotorState) -> bool:
    return s.status not in (mm.MotorStatus.MOVING, mm.MotorStatus.HOMING) and all(
        abs(m.velocity_mm_s) < 1e-6 for m in s.motors)


DETECTIONS = frozenset({"detections"})  # the on-demand feed a locate reads (inputs.ON_DEMAND)


def locate(r: RunContext, object_id: str) -> Step:
    """The first good detection of `object_id` in a frame taken after the mark (base frame, 4x4).

    tool/detections is subscribed only while these waits run (`feeds`; the engine releases it when they end,
    however they end). Frames count from the subscription's first frame (inputs.OnDemand) when that is
    after the mark: the tool head detects at the camera rate only once Zenoh's matching shows it a subscriber, and
    whatever came before the subscription's first frame would not have been there had it started only now."""
    p = r.params.locate
    since, fence = r.mark, None
    for attempt in range(p.retries + 1):
        until = since + int(p.max_age_s * 1e9)
        try:
            if fence is None:  # both waits time out `locate_s` after the mark, as one wait did
                fence = yield Until(lambda w: w.feeds_from.get("detections") or None, r.params.timeouts.locate_s,
                                    "a detections frame", feeds=DETECTIONS)
                since = max(since, fence)
                until = since + int(p.max_age_s * 1e9)

            scan = Scan(since, until, lambda fd: fd[0].frame_stamp_ns,
                        lambda fd: fd[1].reprojection_error_px <= p.max_reprojection_px)

            def fresh(w: Any, scan: Scan = scan) -> tuple[Any, Any] | None:
                return scan(w.detections.get(object_id))

            frame, det = yield Until(fresh, r.params.timeouts.locate_s, f"a fresh detection of {object_id}",
                                     feeds=DETECTIONS)
            mark(r, frame.frame_stamp_ns)
            return np.reshape(det.pose_base, (4, 4))
        except StepFailed as f:
            if attempt == p.retries:
                raise StepFailed("not_located", f"{object_id} not detected ({f.message})") from f
            mark(r, until)
            since = r.mark
            r.note(f"re-locating {object_id} (attempt {attempt + 2})")
    raise AssertionError("unreachable")


def at(pose: np.ndarray, offset_mm: list[float]) -> np.ndarray:
    return np.asarray(pose[:3, :3] @ np.asarray(offset_mm) + pose[:3, 3])


def still_at(r: RunContext, point: np.ndarray, offset_then: np.ndarray) -> np.ndarray:
    """A fixed point seen when the stage was at `offset_then`, in the base frame of now.

    Fine moves translate the base along its own axes, so a fixed point shifts by minus the move.
    """
    return np.asarray(point - (r.base_offset - offset_then))
