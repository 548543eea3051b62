"""tool/track in the monitor: each tracked object's pose and state, subscribed only while the task samples."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import rerun as rr

from services.common.messages import CodecError, decode
from services.interfaces import toolhead as th
from services.interfaces.task import TaskState, TaskStateName

from .decode import pose4

if TYPE_CHECKING:
    from .handlers import MonitorLogger

TRACK = "tool/track"
# The tool head tracks only while tool/track has a subscriber (docs/toolhead.md): the monitor subscribes only
# while the task runner's force loop does (sample, and the retract that follows the mouth out), so watching
# costs the tool head no frame it would not process anyway.
TRACK_STATES = frozenset({TaskStateName.SAMPLE, TaskStateName.RETRACT})
COLORS = {"tracking": [60, 160, 255], "coasting": [255, 170, 40], "lost": [220, 50, 50]}
# Each object drawn about 10 Hz: every third frame of the 30 Hz stream, its jitter allowed for; a new state at once.
PERIOD_NS = 90_000_000
VELOCITY_ARROW_S = 0.2  # the velocity drawn as the distance it covers in this long


def tool_track(lg: MonitorLogger, msg: th.Track, stamp_ns: int) -> None:
    """The object's filtered position as a point coloured by its state, its velocity as an arrow, its state."""
    state = str(msg.state)
    last = lg._tracks.get(msg.object_id)
    if last is not None and last[0] == state and (state == "lost" or 0 <= msg.stamp_ns - last[1] < PERIOD_NS):
        return  # a lost track repeats its last pose every frame: drawn once, when it is lost
    lg._tracks[msg.object_id] = (state, msg.stamp_ns)
    lg.time(msg.stamp_ns)
    p = pose4(msg.pose_base)[:3, 3]
    color = [COLORS.get(state, [200, 200, 200])]
    entity = f"world/robot/track/{msg.object_id}"
    lg.log(entity, rr.Points3D([p], radii=3.0, colors=color, labels=[f"{msg.object_id} ({state})"],
                               show_labels=False))
    lg.log(f"{entity}/velocity", rr.Arrows3D(origins=[p], vectors=[np.asarray(msg.velocity_mm_s) * VELOCITY_ARROW_S],
                                             colors=color))
    if last is None or last[0] != state:
        lg.log(f"tool/track/{msg.object_id}", rr.StateChange(state=state))
    lg.scalar(f"plots/track/{msg.object_id}/position_std_mm", msg.position_std_mm)


class TrackFollower:
    """Declares the tool/track subscriber while the task runner is in TRACK_STATES, on the monitor's thread
    (the task/state handler's), and undeclares it after; its samples go through the node's inbox."""

    def __init__(self, node: Any) -> None:
        self.node = node
        self.sub: Any = None
        self.declared = 0  # times subscribed (tests, the summary)

    def on_task_state(self, payload: bytes) -> None:
        try:
            st = decode(payload, TaskState)
        except CodecError:
            return  # the task/state handler counts it
        self.want(st.state in TRACK_STATES)

    def want(self, on: bool) -> None:
        if on and self.sub is None:
            key = f"{self.node.keys.prefix}/{TRACK}"
            self.sub = self.node.session.declare_subscriber(key, lambda s: self.node._enqueue(TRACK, s))
            self.declared += 1
        elif not on and self.sub is not None:
            self.sub.undeclare()
            self.sub = None

    def close(self) -> None:
        self.want(False)
