"""Decoding of the runner's inputs into the World: which keys it listens to and what each updates."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import zenoh

from services.common.keys import Keys
from services.common.latch import estop_payload_words
from services.common.messages import CodecError, decode
from services.common.runtime import ThrottledLog
from services.interfaces import topics

from .window import StampWindow
from .world import KinAngles, World

log = logging.getLogger(__name__)


def SUBSCRIPTIONS(k: Keys) -> list[tuple[str, str]]:
    """(key, inbox tag) of every input subscribed for the runner's whole life: the streams below but the
    on-demand ones, and the e-stop."""
    return [(f"{k.prefix}/{suffix}", tag) for tag, (suffix, _, _) in STREAMS.items()
            if tag not in ON_DEMAND] + [(k.safety_estop, "estop")]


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
# What the World keeps of an input, where that is less than the decoded message (validated whole either way).
KEEP: dict[str, Callable[[Any], Any]] = {"kin_state": KinAngles.of}
# The periodic states (no events): between runs they need not wake the dispatcher (restinbox.RestInbox).
PERIODIC: frozenset[str] = frozenset({"motors_state", "kin_state", "base_state", "suction", "force", "tool_status",
                                      "detections"})
# Inputs subscribed only while a step needs them (OnDemand): the tool head detects only while someone
# subscribes to tool/detections, and each detection costs the runner a Zenoh hop, a wake-up and a decode.
ON_DEMAND: frozenset[str] = frozenset({"detections"})

# (key, inbox tag) -> a function that undeclares the subscription: how OnDemand subscribes (tests replace it).
Subscribe = Callable[[str, str], Callable[[], None]]


def zenoh_subscribe(node: Any) -> Subscribe:
    """Subscriptions on the node's session whose callbacks only enqueue, as Node.subscribe's do."""
    def subscribe(key: str, tag: str) -> Callable[[], None]:
        sub = node.session.declare_subscriber(key, lambda s: node._enqueue(tag, s))
        return sub.undeclare
    return subscribe


class OnDemand:
    """One input subscribed only while `want(True)`: declared at the first want, undeclared at the first
    unwant (and at close). Samples already in the inbox are still decoded as usual."""

    def __init__(self, subscribe: Subscribe, key: str, tag: str) -> None:
        self._subscribe, self.key, self.tag = subscribe, key, tag
        self._undeclare: Callable[[], None] | None = None
        self.declared = 0  # how many times it was subscribed (tests, logs)

    @property
    def active(self) -> bool:
        return self._undeclare is not None

    def want(self, on: bool) -> None:
        if on and self._undeclare is None:
            self._undeclare = self._subscribe(self.key, self.tag)
            self.declared += 1
            log.debug("subscribed to %s", self.key)
        elif not on and self._undeclare is not None:
            undeclare, self._undeclare = self._undeclare, None
            try:
                undeclare()
            except Exception as exc:  # a closed session at shutdown: nothing left to undeclare
                log.debug("undeclaring %s failed: %s", self.key, exc)
            log.debug("unsubscribed from %s", self.key)

    def close(self) -> None:
        self.want(False)


def detections_feed(node: Any, subscribe: Subscribe | None = None) -> OnDemand:
    """tool/detections, wanted while a step that locates runs (steps.DETECTING), from the step's start: well
    before the mark its locate starts from (after arriving at the station), so the locate sees every frame
    stamped after that mark, as with a permanent subscription. A node without a session (in-process tests)
    has its inputs delivered by the test itself."""
    if subscribe is None:
        subscribe = zenoh_subscribe(node) if hasattr(node, "session") else lambda _k, _t: lambda: None
    return OnDemand(subscribe, node.keys.tool_detections, "detections")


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
        if (keep := KEEP.get(tag)) is not None:
            msg = keep(msg)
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
