"""Decoding of the runner's inputs into the World: which keys it listens to and what each updates."""

from __future__ import annotations

import logging
from typing import Any

import zenoh

from services.common.keys import Keys
from services.common.latch import estop_payload_words
from services.common.messages import CodecError, decode
from services.common.runtime import ThrottledLog
from services.interfaces import topics

from .window import StampWindow
from .world import World

log = logging.getLogger(__name__)


def SUBSCRIPTIONS(k: Keys) -> list[tuple[str, str]]:
    """(key, inbox tag) of every input: the streams below and the e-stop."""
    return [(f"{k.prefix}/{suffix}", tag) for tag, (suffix, _, _) in STREAMS.items()] + [(k.safety_estop, "estop")]


def declare(node: Any) -> None:
    """The runner's queryable, its subscriptions and the liveliness of every service."""
    k = node.keys
    node.queryable(k.task_cmd, "cmd")
    for key, tag in SUBSCRIPTIONS(k):
        node.subscribe(key, tag)
    node.watch_alive(k.alive("*"), "alive")


# inbox tag -> (key suffix, World attribute holding the latest or None, World history or None). The
# message type of each comes from the topic registry, never from a table here.
STREAMS: dict[str, tuple[str, str | None, str | None]] = {
    "motors_state": ("motors/state", "motors", "motors_hist"),
    "kin_state": ("kinematics/state", "kin", "kin_hist"),
    "base_state": ("base/state", "base", "base_hist"),
    "suction": ("tool/suction/state", "suction", "suction_hist"),
    "force": ("tool/force", "force", "force_hist"),
    "tool_status": ("tool/status", "tool_status", None),
    "motors_events": ("motors/events", None, "motor_events"),
    "base_events": ("base/events", None, "base_events"),
    "detections": ("tool/detections", None, None),
}
TYPES: dict[str, Any] = {tag: topics.BY_SUFFIX[suffix].type for tag, (suffix, _, _) in STREAMS.items()}


def _frame_stamp(fd: Any) -> int:
    return int(fd[0].frame_stamp_ns)


class Inputs:
    """Decodes samples into the World; a sample that does not decode or whose stamp lies outside the
    window changes nothing (one throttled log line per kind, with a count)."""

    def __init__(self, world: World, window: StampWindow) -> None:
        self.world = world
        self.window = window
        self._bad: dict[str, ThrottledLog] = {}

    def on_alive(self, sample: zenoh.Sample) -> str | None:
        """Apply a liveliness change; returns the name of a service whose token went away."""
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.world.alive.add(name)
            return None
        self.world.alive.discard(name)
        return name

    def on_sample(self, tag: str, sample: zenoh.Sample) -> bool:
        """Apply one input; False when it was rejected."""
        data = sample.payload.to_bytes()
        w = self.world
        if tag == "estop":
            # Any sample on the e-stop key counts, even one that does not decode: fail safe. Who and why in
            # words (`cli (operator): "patient moved"`), never the payload itself.
            w.estop = estop_payload_words(data)
            return True
        _, latest, hist = STREAMS[tag]
        try:
            msg: Any = decode(data, TYPES[tag])
        except CodecError as exc:
            self._throttled(tag)(exc)
            return False
        if not self.window.accept(msg.stamp_ns, tag):
            return False
        w.stamp(msg.stamp_ns)
        if latest is not None:
            setattr(w, latest, msg)
        if hist is not None:
            getattr(w, hist).append(msg)
        if tag == "detections":
            for d in msg.detections:
                dh = w.detections.get(d.object_id)
                if dh is None:
                    # Waits pick a detection by its frame's stamp (moves.locate): the age bound uses it too.
                    dh = w.detections[d.object_id] = w.history(1024, _frame_stamp)
                dh.append((msg, d))
        return True

    def _throttled(self, tag: str) -> ThrottledLog:
        t = self._bad.get(tag)
        if t is None:
            t = self._bad[tag] = ThrottledLog(log, f"bad {tag} sample ignored")
        return t
