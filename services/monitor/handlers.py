"""One small logging function per key: decode a bus sample and log it to Rerun in the monitor's layout."""

from __future__ import annotations

import logging
import math
import weakref
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
import rerun as rr

from services.common.messages import CodecError, decode
from services.common.runtime import ThrottledLog
from services.interfaces import kinematics as kin
from services.interfaces import motors as mot
from services.interfaces import task as tsk
from services.interfaces import topics

from .body import RobotView, load_view, log_body, swab_geometry, swab_held
from .decode import pose4
from .plots import PlotBuffer
from .tool_handlers import (
    base_state,
    camera_frame,
    detections,
    sim_world,
    suction_state,
    tool_force,
    tool_status,
)
from .track import TRACK, tool_track

log = logging.getLogger(__name__)

def _transform(flat: list[float]) -> rr.Transform3D:
    T = pose4(flat)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


class MonitorLogger:
    """Logs decoded samples to one RecordingStream and counts every row it logs, per entity path.

    The same object serves the live monitor and the replay converter, so both produce the same layout.
    The live monitor batches the plots (`batch_plots`: sent by `flush_plots`, one chunk per entity); the
    replay converter logs each row at once, stamped with the recorded receive time it sets as `log_time`.
    """

    def __init__(self, rec: rr.RecordingStream, view: RobotView | None = None, batch_plots: bool = False) -> None:
        self.rec = rec
        self.plots = PlotBuffer(rec) if batch_plots else None
        self._source_ns = 0  # the `source` time last set
        self.view = view if view is not None else _views.get(rec) or load_view()
        self.rows: Counter[str] = Counter()  # entity path -> rows logged
        self.samples: Counter[str] = Counter()  # key suffix -> samples logged
        self.invalid: Counter[str] = Counter()  # key suffix -> samples that did not decode
        self.unhandled: Counter[str] = Counter()
        self._bad: dict[str, ThrottledLog] = {}
        self._task_state: str | None = None
        self._motor_status: str | None = None
        self._tool_health: str | None = None
        self._base_status: str | None = None
        self._sim_events: list[str] = []  # the simulator's rolling event list as last logged
        self._sim_static: dict[str, object] = {}  # sim entities logged only when they change
        self._swab_held = False
        self._sealed = False  # the suction cup's last state
        self._tool_has_swab = False  # the kinematics' tool point includes a swab
        self._body_ns: int | None = None  # source stamp of the body last drawn
        self._body_alpha: list[float] | None = None  # and its angles
        self._base_logged = False
        self._tracks: dict[str, tuple[str, int]] = {}  # tool/track: per object, the state and stamp last drawn

    # --- helpers used by the handlers ---------------------------------------------------------
    def time(self, stamp_ns: int) -> None:
        """The `source` timeline: the message's own stamp (Rerun adds its `log_time` by itself)."""
        self._source_ns = int(stamp_ns)
        self.rec.set_time("source", timestamp=np.datetime64(self._source_ns, "ns"))  # exact: no float seconds
        if not self._base_logged:
            # The robot base in the world, until the simulator (if any) reports where it really is.
            self._base_logged = True
            base = _base_poses.get(self.rec)
            if base is not None:
                self.log("world/robot", _transform(base))

    def log(self, path: str, *archetypes: Any) -> None:
        self.rec.log(path, *archetypes)
        self.rows[path] += 1

    def update_swab(self) -> None:
        """Draw the swab on the cup while one is held: the cup sealed (on a swab's handle) or the tool point
        on a swab's head; it rides on the tip frame, so it is logged only when picked up or let go."""
        held = self._sealed or self._tool_has_swab
        if held != self._swab_held:
            self.log("world/robot/tip/swab",
                     swab_geometry(self.view.model, self.view.body) if held else rr.Clear(recursive=False))
            self._swab_held = held

    def scalar(self, path: str, value: Any) -> None:
        if isinstance(value, bool):
            value = float(value)
        if isinstance(value, int | float) and math.isfinite(value):
            self.plot(path, float(value))

    def plot(self, path: str, value: float | list[float]) -> None:
        """One plot row (a float or one value per series) at the current `source` time."""
        if self.plots is not None and value != []:
            self.plots.add(path, self._source_ns, value)
            self.rows[path] += 1
        else:
            self.log(path, rr.Scalars(value))

    def flush_plots(self) -> None:
        if self.plots is not None:
            self.plots.flush()

    # --- entry point ----------------------------------------------------------------------------
    def log_sample(self, key_suffix: str, payload: bytes, stamp_ns: int, decoded: Any = None) -> bool:
        """Log one sample of `<prefix>/<key_suffix>`; `stamp_ns` (receive time) is used when the message has none.

        The payload is decoded with the key's type from the topic registry (binary keys are passed as bytes),
        unless the caller already did (`decoded`).
        Returns False for a key without a handler or a payload that does not decode (counted, never raised).
        """
        handler = HANDLERS.get(key_suffix)
        topic = topics.lookup(key_suffix)
        if handler is None or topic is None:
            self.unhandled[key_suffix] += 1
            return False
        try:
            msg: Any = decoded if decoded is not None else payload if topic.type is None else decode(
                payload, topic.type)
            handler(self, msg, stamp_ns)
        except (CodecError, ValueError) as exc:
            self.invalid[key_suffix] += 1
            bad = self._bad.get(key_suffix)
            if bad is None:
                bad = self._bad[key_suffix] = ThrottledLog(log, f"monitor: {key_suffix} sample not logged",
                                                           level=logging.WARNING)
            bad(exc)
            return False
        self.samples[key_suffix] += 1
        return True


# --- handlers: one per key suffix ----------------------------------------------------------------
def kinematics_state(lg: MonitorLogger, st: kin.KinematicsState, stamp_ns: int) -> None:
    lg.time(st.stamp_ns)
    v = lg.view
    # The body from the bending angles with the kinematics' own arc model (backbone_mm is its centre line),
    # at most body_max_hz by source stamp: a smooth picture for a fraction of the cost of every state.
    # A body at rest (the very angles last drawn) is drawn again only at body_rest_hz: the view keeps the
    # latest one, and a viewer that joins after the server dropped old data still gets one soon.
    rest = st.alpha_rad == lg._body_alpha
    period_ns = int(1e9 / (v.body.body_rest_hz if rest else v.body.body_max_hz))
    if lg._body_ns is None or not 0 <= st.stamp_ns - lg._body_ns < period_ns:
        log_body(lg.log, v.model, v.body, st.alpha_rad)
        lg._body_ns, lg._body_alpha = st.stamp_ns, list(st.alpha_rad)
    lg.log("world/robot/tip", _transform(st.tip_pose))
    lg.log("world/robot/tool", _transform(st.tool_pose))
    lg._tool_has_swab = swab_held(v.model, pose4(st.tip_pose), pose4(st.tool_pose))
    lg.update_swab()
    lg.plot("plots/alpha_deg", [math.degrees(a) for a in st.alpha_rad])


def motors_state(lg: MonitorLogger, st: mot.MotorState, stamp_ns: int) -> None:
    lg.time(st.stamp_ns)
    # One entity per quantity with eight series (named c1..c8 by the static SeriesLines): 2 log calls, not 16.
    lg.plot("plots/cable_mm", [m.cable_mm for m in st.motors])
    lg.plot("plots/following_error_mm", [m.following_error_mm for m in st.motors])
    status = str(st.status)
    if status != lg._motor_status:
        lg.log("motors/status", rr.StateChange(state=status))
        lg._motor_status = status


def motors_events(lg: MonitorLogger, ev: mot.MotorEvent, stamp_ns: int) -> None:
    lg.time(ev.stamp_ns)
    level = "WARN" if str(ev.kind) in ("fault", "estop") else "INFO"
    reason = f" ({ev.reason})" if ev.reason else ""
    lg.log("motors/events", rr.TextLog(f"{ev.kind}{reason} {ev.cmd or ''} {ev.detail}".strip(), level=level))


def task_state(lg: MonitorLogger, st: tsk.TaskState, stamp_ns: int) -> None:
    lg.time(st.stamp_ns)
    names = list(tsk.TaskStateName)
    lg.scalar("task/state_index", names.index(st.state))
    lg.scalar("task/progress", st.progress)
    if str(st.state) != lg._task_state:
        lg.log("task/state", rr.StateChange(state=str(st.state)))
        lg._task_state = str(st.state)


def task_events(lg: MonitorLogger, ev: tsk.TaskEvent, stamp_ns: int) -> None:
    lg.time(ev.stamp_ns)
    kind = str(ev.kind)
    if kind == "transition":
        text = f"{ev.source} -> {ev.dest} ({ev.trigger}) {ev.reason}".strip()
        level = "WARN" if str(ev.dest) in ("aborting", "fault") else "INFO"
    elif kind == "command":
        text = f"{ev.key}: {ev.request[:200]} -> {ev.reply[:200]}"
        level = "DEBUG"
        _log_target(lg, ev.key, ev.request)
    else:
        text, level = f"{ev.reason} {ev.trigger}".strip(), "INFO"
    lg.log("task/events", rr.TextLog(text, level=level))


def _log_target(lg: MonitorLogger, key: str, request: str) -> None:
    """A target pose: the `target_mm` (and approach `direction`) of an IK or plan request the task sent."""
    if not key.endswith(("kinematics/ik", "kinematics/plan")) or not request:
        return
    try:
        req: kin.IkRequest | kin.PlanRequest = (
            decode(request.encode(), kin.IkRequest) if key.endswith("kinematics/ik")
            else decode(request.encode(), kin.PlanRequest))
    except CodecError:
        return
    target = req.target_mm
    if target is None:
        return
    lg.log("world/robot/targets", rr.Points3D([target], radii=3.0, colors=[[230, 40, 40]], labels=["target"],
                                                     show_labels=False))
    direction = req.direction
    if direction is not None:
        lg.log("world/robot/targets/direction",
               rr.Arrows3D(origins=[target], vectors=[[20.0 * v for v in direction]], colors=[[230, 40, 40]]))


Handler = Callable[[MonitorLogger, Any, int], None]

# Key suffix (after `<prefix>/`) -> handler of its decoded message; the types come from the topic registry.
HANDLERS: dict[str, Handler] = {
    "kinematics/state": kinematics_state,
    "motors/state": motors_state,
    "motors/events": motors_events,
    "task/state": task_state,
    "task/events": task_events,
    "tool/camera/frame": camera_frame,
    "tool/detections/view": detections,
    "tool/detections": detections,  # recordings only (REPLAY_ONLY): a recorder may keep the full stream
    "tool/suction/state": suction_state,
    "tool/force": tool_force,
    "tool/status": tool_status,
    "sim/world": sim_world,
    "base/state": base_state,
    "tool/track": tool_track,  # live: subscribed only while the task samples (ON_DEMAND, track.TrackFollower)
}

# Keys logged from a recording (`swab replay --to-rerun`) but never subscribed by the live monitor: the
# full-rate detections are the task runner's; the live monitor takes the viewers' copy, which the tool head
# then makes at only view_hz (subscribing to tool/detections would make it detect at the camera rate).
REPLAY_ONLY = frozenset({"tool/detections"})
# And the other way round: a recording's view copy repeats messages of its tool/detections (the same bytes),
# so the replay converter logs only the full stream.
LIVE_ONLY = frozenset({"tool/detections/view"})
# Keys the live monitor subscribes to only while they are made for someone else anyway (track.TRACK_STATES).
ON_DEMAND = frozenset({TRACK})

_base_poses: weakref.WeakKeyDictionary[rr.RecordingStream, list[float]] = weakref.WeakKeyDictionary()


def set_base_pose(rec: rr.RecordingStream, pose: np.ndarray | list[float]) -> None:
    """The robot base's pose in the world (e.g. the station's home), logged with the first sample."""
    _base_poses[rec] = [float(v) for v in np.asarray(pose, dtype=float).reshape(-1)]


_views: weakref.WeakKeyDictionary[rr.RecordingStream, RobotView] = weakref.WeakKeyDictionary()


def set_view(rec: rr.RecordingStream, view: RobotView) -> None:
    """The robot model and camera a recording is drawn with (else the package's configs)."""
    _views[rec] = view


_loggers: weakref.WeakKeyDictionary[rr.RecordingStream, MonitorLogger] = weakref.WeakKeyDictionary()


def log_sample(rec: rr.RecordingStream, key_suffix: str, payload: bytes, stamp_ns: int) -> bool:
    """Log one recorded sample into `rec` with the live monitor's layout (for the replay converter)."""
    if key_suffix in LIVE_ONLY:
        return False
    lg = _loggers.get(rec)
    if lg is None:
        lg = _loggers[rec] = MonitorLogger(rec)
    return lg.log_sample(key_suffix, payload, stamp_ns)
