"""Motion and tool primitives as step coroutines: plan + trajectory, base-stage moves, suction, locate."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from services.interfaces.platform import BaseCmd, BaseReply, BaseRequest
from services.kinematics.messages import PlanMode, PlanReply, PlanRequest
from services.motors import messages as mm

from .ops import Query, Step, StepFailed, Until
from .world import first

if TYPE_CHECKING:
    from .runner import Runner

CLIENT = "task"


def _hdr(r: Runner) -> dict[str, Any]:
    return {"id": r.next_id(), "stamp_ns": r.world.now_ns(), "seq": 0}


def motors_cmd(r: Runner, cls: type, motion: bool = False, **kw: Any) -> Query:
    return Query(r.keys.motors_cmd, cls(**_hdr(r), client=CLIENT, **kw), mm.MotorReply,
                 r.params.timeouts.query_s, motion=motion)


def follow_plan(r: Runner, plan: PlanReply) -> Step:
    """Send a plan's setpoints as one trajectory and wait for its `done` event."""
    q = motors_cmd(r, mm.Trajectory, motion=True, points=plan.points)
    cmd_id = q.msg.id  # type: ignore[attr-defined]
    yield q
    ev = yield Until(lambda w: w.done_event(cmd_id), plan.duration_s + r.params.motion.margin_s,
                     f"motion {cmd_id} to finish")
    mark(r, ev.stamp_ns)
    if ev.reason != mm.DoneReason.COMPLETED:
        raise StepFailed("motion_interrupted", f"motion {cmd_id} ended: {ev.reason} {ev.detail}")
    r.alpha_cmd = list(plan.points[-1].alpha_rad)


def move_tool(r: Runner, target_mm: np.ndarray, direction: np.ndarray | None, swab_held: bool,
              speed_mm_s: float | None = None) -> Step:
    """A straight tool-point line from the last commanded configuration (checked against the workspace)."""
    m = r.params.motion
    plan = yield Query(r.keys.kinematics_plan, PlanRequest(
        **_hdr(r), mode=PlanMode.CARTESIAN, start_alpha_rad=r.alpha_cmd,
        target_mm=[float(v) for v in target_mm],
        direction=None if direction is None else [float(v) for v in direction / np.linalg.norm(direction)],
        max_speed_mm_s=speed_mm_s or m.speed_mm_s, max_accel_mm_s2=m.accel_mm_s2, rate_hz=m.rate_hz,
        swab_held=swab_held), PlanReply, r.params.timeouts.query_s)
    yield from follow_plan(r, plan)


def tool_pose(r: Runner, alpha: list[float], swab_held: bool) -> Step:
    """The model's tool pose (base frame) for `alpha`: where the tool is when the arm is there."""
    from services.kinematics.messages import FkReply, FkRequest

    rep = yield Query(r.keys.kinematics_fk, FkRequest(**_hdr(r), alpha_rad=alpha, swab_held=swab_held), FkReply,
                      r.params.timeouts.query_s)
    return np.reshape(rep.tool_pose, (4, 4))


def move_joints(r: Runner, alpha: list[float]) -> Step:
    m = r.params.motion
    plan = yield Query(r.keys.kinematics_plan, PlanRequest(
        **_hdr(r), mode=PlanMode.JOINT, start_alpha_rad=r.alpha_cmd, target_alpha_rad=alpha,
        max_speed_rad_s=m.joint_speed_rad_s, max_accel_rad_s2=m.joint_accel_rad_s2, rate_hz=m.rate_hz),
        PlanReply, r.params.timeouts.query_s)
    yield from follow_plan(r, plan)


def base(r: Runner, cmd: str, station: str | None = None, delta_mm: np.ndarray | None = None,
         speed_mm_s: float | None = None) -> Step:
    """A base-stage motion, replied to when the stage has stopped; anything but `arrived` fails the step."""
    req = BaseRequest(**_hdr(r), cmd=BaseCmd(cmd), station=station,
                      delta_mm=None if delta_mm is None else [float(v) for v in delta_mm],
                      speed_mm_s=speed_mm_s, wait=True)
    rep = yield Query(r.keys.base_cmd, req, BaseReply, r.params.timeouts.base_s, motion=True)
    # Where the stage is, also after an interrupted move: a retract must know how deep it really went.
    r.base_station = rep.station
    r.base_offset = np.asarray(rep.offset_mm, dtype=float)
    mark(r, rep.stamp_ns)
    if rep.result != "arrived":
        raise StepFailed("base_interrupted", f"base {cmd} ended {rep.result}")
    return rep


def suction(r: Runner, cmd: str) -> Step:
    from services.vision import messages as vm

    rep = yield Query(r.keys.tool_suction_cmd, vm.SuctionCommand(**_hdr(r), cmd=vm.SuctionCmd(cmd), client=CLIENT),
                      vm.SuctionReply, r.params.timeouts.query_s)
    mark(r, rep.stamp_ns)
    return rep


def mark(r: Runner, stamp_ns: int) -> None:
    """Advance the steps' deterministic time to `stamp_ns` (a reply's or an input's own stamp)."""
    r.mark = max(r.mark, stamp_ns)


def wait_input(r: Runner, hist: str, what: str, timeout_s: float, pred: Any = lambda _x: True,
               after: bool = False) -> Step:
    """The first input of `hist` stamped at or after the mark (strictly after with `after`) that satisfies
    `pred`, within `timeout_s` of the mark; the mark moves to its stamp."""
    since = r.mark + (1 if after else 0)
    until = since + int(timeout_s * 1e9)
    x = yield Until(lambda w: first(getattr(w, hist), since, until, lambda m: m.stamp_ns, pred), timeout_s, what)
    mark(r, x.stamp_ns)
    return x


def locate(r: Runner, object_id: str) -> Step:
    """The first good detection of `object_id` in a frame taken after the mark (base frame, 4x4)."""
    p = r.params.locate
    for attempt in range(p.retries + 1):
        since = r.mark
        until = since + int(p.max_age_s * 1e9)

        def fresh(w: Any, since: int = since, until: int = until) -> tuple[Any, Any] | None:
            return first(w.detections.get(object_id, ()), since, until, lambda fd: fd[0].frame_stamp_ns,
                         lambda fd: fd[1].reprojection_error_px <= p.max_reprojection_px)

        try:
            frame, det = yield Until(fresh, r.params.timeouts.locate_s, f"a fresh detection of {object_id}")
            mark(r, frame.frame_stamp_ns)
            return np.reshape(det.pose_base, (4, 4))
        except StepFailed as f:
            if attempt == p.retries:
                raise StepFailed("not_located", f"{object_id} not detected ({f.message})") from f
            mark(r, until)
            r.note(f"re-locating {object_id} (attempt {attempt + 2})")
    raise AssertionError("unreachable")


def at(pose: np.ndarray, offset_mm: list[float]) -> np.ndarray:
    return np.asarray(pose[:3, :3] @ np.asarray(offset_mm) + pose[:3, 3])


def still_at(r: Runner, point: np.ndarray, offset_then: np.ndarray) -> np.ndarray:
    """A fixed point seen when the stage was at `offset_then`, in the base frame of now.

    Fine moves translate the base along its own axes, so a fixed point shifts by minus the move.
    """
    return np.asarray(point - (r.base_offset - offset_then))
