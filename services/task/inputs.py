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
    "track": ("tool/track", None, "track_hist"),
}
TYPES: dict[str, Any] = {tag: topics.BY_SUFFIX[suffix].type for tag, (suffix, _, _) in STREAMS.items()}
# What the World keeps of an input, where that is less than the decoded message (validated whole either way).
KEEP: dict[str, Callable[[Any], Any]] = {"kin_state": KinAngles.of}
# The periodic states (no events): between runs they need not wake the dispatcher (restinbox.RestInbox).
PERIODIC: frozenset[str] = frozenset({"motors_state", "kin_state", "base_state", "suction", "force", "tool_status",
                                      "detections", "track"})
# Inputs subscribed only while a step needs them (OnDemand): the tool head detects only while someone
# subscribes to tool/detections or tool/track, and each sample costs the runner a Zenoh hop, a wake-up and a
# decode. tool/track: while the force loop runs (services/task/contact.py).
ON_DEMAND: frozenset[str] = frozenset({"detections", "track"})
# The stamp an on-demand input's first sample behind its fence sets in `World.feeds_from`.
FEED_STAMP: dict[str, Callable[[Any], int]] = {"detections": lambda m: int(m.frame_stamp_ns),
                                               "track": lambda m: int(m.stamp_ns)}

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
    unwant (and at close). Samples already in the inbox are still decoded as usual.

    Each declaration puts a fence (`FENCE`, with its generation) in the inbox behind everything queued so
    far; once the runner takes it, the first detections frame taken after it sets `World.feeds_from[tag]`
    (its frame stamp; `Runner.handle`, `Inputs.on_sample`). Whatever was queued before the subscription
    existed (and whatever a permanent subscription would have queued by then) is taken before the fence,
    and from that first frame on every frame of the tool head's one reliable publisher follows in order, so
    a wait that counts from it sees the same frames however long the input was unsubscribed."""

    def __init__(self, subscribe: Subscribe, key: str, tag: str,
                 fence: Callable[[str, Any], None] = lambda _t, _i: None) -> None:
        self._subscribe, self.key, self.tag, self._fence = subscribe, key, tag, fence
        self._undeclare: Callable[[], None] | None = None
        self.declared = 0  # how many times it was subscribed: the generation of the current one (tests, logs)

    @property
    def active(self) -> bool:
        return self._undeclare is not None

    def current(self, item: Any) -> bool:
        """Whether a fence taken from the inbox is that of the subscription declared now."""
        return self.active and item == (self.tag, self.declared)

    def want(self, on: bool) -> None:
        if on and self._undeclare is None:
            self._undeclare = self._subscribe(self.key, self.tag)
            self.declared += 1
            self._fence(FENCE, (self.tag, self.declared))
            log.debug("subscribed to %s", self.key)
        elif not on and self._undeclare is not None:
            undeclare, self._undeclare = self._undeclare, None
            try:
                undeclare()
            except Exception as exc:  # a closed session at shutdown: nothing left to undeclare
                log.debug("undeclaring %s failed: %s", self.key, exc)
            log.debug("unsubscribed from %s", self.key)

    def follow(self, feeds: frozenset[str], world: World) -> None:
        """Subscribed exactly while the step engine's current wait reads this input (`Until.feeds`)."""
        on = self.tag in feeds
        if not on:
            world.feeds_from.pop(self.tag, None)
        self.want(on)

    def fenced(self, item: Any, world: World) -> None:
        """The fence taken from the inbox: the next frame taken sets `feeds_from` (0 until then)."""
        if self.current(item):  # a fence of an earlier subscription counts for nothing
            world.feeds_from[self.tag] = 0

    def close(self) -> None:
        self.want(False)


FENCE = "feed_fence"  # the inbox tag of OnDemand's fences (never a Zenoh input)


def track_feed(node: Any, subscribe: Subscribe | None = None) -> OnDemand:
    """tool/track, wanted while the force loop's waits run (contact.py: `feeds={"track"}`), from the
    sampling's insertion to its back-off: the tool head tracks only while the key has a subscriber."""
    if subscribe is None:
        subscribe = zenoh_subscribe(node) if hasattr(node, "session") else lambda _k, _t: lambda: None
    return OnDemand(subscribe, node.keys.tool_track, "track", node._enqueue)


def detections_feed(node: Any, subscribe: Subscribe | None = None) -> OnDemand:
    """tool/detections, wanted while a locate waits for a fresh detection (moves.locate: its waits carry
    `feeds={"detections"}`), from before its window starts (the fence) to its end. The tool head detects at
    the camera rate only while the key has a subscriber, and starts at its next frame once Zenoh's matching
    tells it; the locate counts frames from the fence, and every frame after that reaches it. A node
    without a session (in-process tests) has its inputs delivered by the test itself."""
    if subscribe is None:
        subscribe = zenoh_subscribe(node) if hasattr(node, "session") else lambda _k, _t: lambda: None
    return OnDemand(subscribe, node.keys.tool_detections, "detections", node._enqueue)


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
        if w.feeds_from.get(tag) == 0:  # the first sample behind an on-demand subscription's fence
            w.feeds_from[tag] = FEED_STAMP[tag](msg)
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
