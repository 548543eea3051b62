"""What the runner takes in, and at what cost: tool/detections subscribed only while a locate waits, the
kinematics states kept as their angles; decisions unchanged by either."""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh

from services.common.bus import Inbound
from services.common.keys import Keys
from services.interfaces.task import TaskStateName as S
from services.task.config import TaskParams
from services.task.inputs import ON_DEMAND, SUBSCRIPTIONS, OnDemand, zenoh_subscribe
from services.task.world import KinAngles

from .task_station import make, notes, start, transitions


def _waiting(r: Any) -> str:
    """What the runner's step waits for now (the `what` of its Until, or the kind of operation)."""
    op = r.engine.waiting_for
    return getattr(op, "what", type(op).__name__)


def _run(tmp_path: Path, gate: bool, station: Any = None) -> tuple[list[str], list[tuple[str, bytes]],
                                                                   list[tuple[str, S, str]], Any]:
    """A whole run on the fake station; with `gate`, detections reach the runner only while it subscribes."""
    r, st = make(tmp_path, cfg=TaskParams(clock="sim"))
    calls: list[tuple[str, S, str]] = []

    def subscribe(key: str, tag: str) -> Any:
        assert (key, tag) == (r.keys.tool_detections, "detections")
        calls.append(("on", r.state, _waiting(r)))
        return lambda: calls.append(("off", r.state, _waiting(r)))

    # Records what the runner wants; its fences go to the runner's inbox as the real feed's do.
    r.detections = OnDemand(subscribe, r.keys.tool_detections, "detections", r.node._enqueue)
    if gate:
        deliver = st.deliver
        st.deliver = lambda tag, item: None if tag == "detections" and not r.detections.active \
            else deliver(tag, item)  # type: ignore[method-assign]
    if station is not None:
        station(r, st)
    start(r, st)
    assert st.run(lambda: r.state in (S.DONE, S.FAULT, S.IDLE), 200), r.state
    return transitions(st), [(q.key, q.payload) for q in st.tr.sent], calls, r


def test_detections_are_subscribed_only_while_a_locate_waits(tmp_path: Path):
    """The subscription is on from the start of each locate's wait (its fence, then the fresh detection) to
    its end, and off otherwise: while the stage and the arm arrive, while the step acts on what it located,
    in every other step, after the run. A run whose detections arrive only while subscribed sends exactly the
    same commands and queries, with the same stamps, as one that receives them all the time."""
    free = _run(tmp_path / "free", gate=False)
    gated = _run(tmp_path / "gated", gate=True)
    assert gated[3].state == free[3].state == S.DONE, gated[3].last_error
    assert gated[0] == free[0] and gated[0][-1] == "done"
    assert len(gated[1]) == len(free[1]) > 20 and gated[1] == free[1]
    fence, fresh = "a detections frame", "a fresh detection of "
    on = [(S.PICK_SWAB, fence), (S.GO_TO_PATIENT, fence), (S.INTO_TUBE, fence)]
    assert [(st, w) for k, st, w in gated[2] if k == "on"] == on  # declared as the fence wait begins
    offs = [(k, st, w) for k, st, w in gated[2] if k == "off"]
    assert [st for _, st, _ in offs] == [S.PICK_SWAB, S.GO_TO_PATIENT, S.INTO_TUBE]
    assert all(not w.startswith(fresh) and w != fence for _, _, w in offs)  # released when the wait ended
    assert [k for k, _, _ in gated[2]] == ["on", "off"] * 3 and not gated[3].detections.active
    assert gated[3].detections.declared == 3 and not gated[3].world.feeds_from


def test_the_subscription_ends_with_the_wait_however_it_ends(tmp_path: Path):
    """A locate that never sees its object fails after its retries: off at the failure, on again for no
    other step (the abort); an e-stop during a locate's wait cancels it and the subscription with it."""
    from .task_station import OBJECTS

    def blind(r: Any, st: Any) -> None:
        OBJECTS_SAVED.update(OBJECTS)
        OBJECTS.pop("swab_holder")
        stations.append(st)

    OBJECTS_SAVED: dict[str, Any] = {}
    stations: list[Any] = []
    try:
        _, _, calls, r = _run(tmp_path / "blind", gate=True, station=blind)
    finally:
        OBJECTS.update(OBJECTS_SAVED)
    assert r.state != S.DONE and "not_located" in (r.last_error or "")
    # One subscription through the three attempts (a retry's wait follows at once: no churn), released by
    # the failure itself (the abort that follows has no locate).
    assert [(k, st) for k, st, _ in calls] == [("on", S.PICK_SWAB), ("off", S.ABORTING)]
    assert sum("re-locating" in n for n in notes(stations[0])) == 2
    assert not r.detections.active and not r.world.feeds_from

    r, st = make(tmp_path / "estop", cfg=TaskParams(clock="sim"))
    events: list[str] = []
    r.detections = OnDemand(lambda _k, _t: (events.append("on"), lambda: events.append("off"))[1],
                            r.keys.tool_detections, "detections", r.node._enqueue)
    st.deliver = (lambda deliver: lambda tag, item: None if tag == "detections" else deliver(tag, item))(
        st.deliver)  # type: ignore[method-assign]  # never located: the wait stays open
    start(r, st)
    assert st.run(lambda: r.detections.active, 60)
    assert _waiting(r).startswith("a fresh detection of") or _waiting(r) == "a detections frame"
    st.estop()
    assert events == ["on", "off"] and not r.detections.active and r.state == S.FAULT


def test_detections_are_not_among_the_permanent_subscriptions():
    k = Keys("swab")
    tags = [t for _, t in SUBSCRIPTIONS(k)]
    assert "detections" in ON_DEMAND and "detections" not in tags
    assert {"motors_state", "kin_state", "base_state", "suction", "force", "tool_status", "motors_events",
            "base_events", "estop"} == set(tags)


def test_kinematics_states_are_kept_as_their_angles(tmp_path: Path):
    """The World keeps a kinematics state's stamp, seq and angles (all the steps read), not its backbone."""
    r = _run(tmp_path, gate=False)[3]
    w = r.world
    assert isinstance(w.kin, KinAngles) and len(w.kin_hist) > 0
    assert all(isinstance(x, KinAngles) and len(x.alpha_rad) == 4 for x in w.kin_hist)


class _Node:
    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.inbox: queue.Queue[Inbound] = queue.Queue(100)

    def _enqueue(self, tag: str, item: Any) -> None:
        self.inbox.put_nowait(Inbound(tag, item))


def test_on_demand_subscribes_and_unsubscribes_on_the_bus(endpoint: str, session: zenoh.Session):
    """Over Zenoh: a publisher of tool/detections sees a subscriber exactly while the runner wants one (the
    tool head detects only then); the samples reach the inbox with their tag."""
    from services.common.bus import BusConfig, open_session

    node = _Node(session)
    key = Keys("swab").tool_detections
    feed = OnDemand(zenoh_subscribe(node), key, "detections")
    other = open_session(BusConfig(connect=[endpoint]))
    pub = other.declare_publisher(key)
    status: list[bool] = []
    cv = threading.Condition()

    def on_match(m: Any) -> None:
        with cv:
            status.append(bool(getattr(m, "matching", m)))
            cv.notify_all()

    listener = pub.declare_matching_listener(on_match)
    try:
        feed.want(True)
        feed.want(True)  # idempotent: one subscription
        with cv:
            assert cv.wait_for(lambda: status and status[-1], 5.0)
        payload = msgspec.json.encode({"x": 1})
        pub.put(payload)
        got = node.inbox.get(timeout=5.0)
        assert got.tag == "detections" and got.item.payload.to_bytes() == payload
        feed.want(False)
        with cv:
            assert cv.wait_for(lambda: status and not status[-1], 5.0)
        assert feed.declared == 1 and not feed.active
        feed.close()  # nothing left to undeclare
    finally:
        feed.close()
        listener.undeclare()
        pub.undeclare()
        other.close()


def test_heartbeats_are_put_as_the_node_would_encode_them():
    """The heartbeat skips only the outgoing round-trip check: the bytes put are those `encode` makes (and
    decode back to the same heartbeat); a node without raw publishing keeps its own publish."""
    from services.common.messages import decode, encode
    from services.interfaces.safety import Heartbeat
    from services.task.heartbeat import raw_publish

    from .task_fakes import FakeNode

    class RawNode(FakeNode):
        def __init__(self) -> None:
            super().__init__()
            self.raw: list[tuple[str, bytes]] = []

        def publish_raw(self, key: str, payload: bytes) -> None:
            self.raw.append((key, payload))

    node = RawNode()
    hb = Heartbeat(stamp_ns=1_765_800_000_123_456_789, seq=41, client="task")
    raw_publish(node)(node.keys.safety_heartbeat, hb)
    assert node.raw == [(node.keys.safety_heartbeat, encode(hb))]
    assert decode(node.raw[0][1], Heartbeat) == hb
    plain = FakeNode()
    raw_publish(plain)(plain.keys.safety_heartbeat, hb)
    assert plain.published == [(plain.keys.safety_heartbeat, hb)]


def test_rest_inbox_keeps_one_fifo_and_wakes_only_for_waking_items():
    """A lazy item (a periodic state between runs) does not wake a blocked get, which takes it at its timeout
    (the dispatcher's next turn); a waking item wakes it at once and comes after every item put before it."""
    import time

    from services.task.restinbox import RestInbox

    q = RestInbox(4, lazy=lambda tag: tag == "state")
    t0 = time.monotonic()
    with pytest.raises(queue.Empty):
        q.get(timeout=0.2)  # a blocked get ends at its timeout, or when a waking put releases the wake-up
    assert time.monotonic() - t0 >= 0.19
    q.put_nowait(Inbound("state", 1))
    assert q._wake.locked()  # a lazy put leaves no wake-up: a blocked get would sleep on to its timeout
    assert q.get(timeout=0.2).item == 1  # what is queued is taken at once
    got: list[Any] = []
    ready = threading.Event()

    def taker() -> None:
        ready.set()
        got.extend([q.get(timeout=30.0), q.get(timeout=30.0)])

    th = threading.Thread(target=taker)
    th.start()
    assert ready.wait(5.0)
    t1 = time.monotonic()
    q.put_nowait(Inbound("state", 2))
    q.put_nowait(Inbound("cmd", 3))  # wakes the taker, which finds the state first
    th.join(10.0)
    assert [g.item for g in got] == [2, 3] and time.monotonic() - t1 < 10.0
    for i in range(4):
        q.put_nowait(Inbound("cmd", i))
    with pytest.raises(queue.Full):
        q.put_nowait(Inbound("cmd", 4))
    assert q.full() and q.qsize() == 4
    assert [q.get_nowait().item for _ in range(4)] == [0, 1, 2, 3] and q.empty()
    with pytest.raises(queue.Empty):
        q.get_nowait()
    with pytest.raises(queue.Empty):
        q.get(timeout=0.01)  # the stale wake-up of the last waking put: one early turn, then empty


def test_only_periodic_states_may_wait_for_the_next_turn():
    """The lazy tags are the state streams; events, e-stops, liveliness, commands and replies always wake."""
    from services.task.inputs import PERIODIC, STREAMS

    assert {t for t, (_, latest, _) in STREAMS.items() if latest is not None} | {"detections", "track"} == PERIODIC
    assert not {"estop", "alive", "cmd", "reply", "reply_end", "stop_reply", "stop_end", "motors_events",
                "base_events"} & PERIODIC


def test_a_whole_run_subscribes_on_the_bus_only_during_its_locate_waits(tmp_path: Path, endpoint: str,
                                                                          session: zenoh.Session):
    """Over Zenoh: the runner's tool/detections subscription (a real one, on a real session) is what a
    publisher of the key sees matching, on exactly while each locate waits and off for the rest of the run;
    the fake station's detections reach the runner only while the publisher sees it (as the tool head puts
    them), and the run completes."""
    from services.common.bus import BusConfig, open_session

    r, st = make(tmp_path, cfg=TaskParams(clock="sim"))
    bus = _Node(session)
    zsub = zenoh_subscribe(bus)
    other = open_session(BusConfig(connect=[endpoint]))
    pub = other.declare_publisher(r.keys.tool_detections)
    status: list[bool] = []
    seen: list[tuple[bool, S, str]] = []
    cv = threading.Condition()

    def on_match(m: Any) -> None:
        with cv:
            status.append(bool(getattr(m, "matching", m)))
            cv.notify_all()

    def settled(on: bool) -> None:  # the publisher's view follows the runner's want, within Zenoh's latency
        with cv:
            assert cv.wait_for(lambda: bool(status) and status[-1] == on, 5.0), (on, status)
        seen.append((on, r.state, _waiting(r)))

    def subscribe(key: str, tag: str) -> Any:
        undeclare = zsub(key, tag)
        settled(True)

        def off() -> None:
            undeclare()
            settled(False)
        return off

    listener = pub.declare_matching_listener(on_match)
    try:
        r.detections = OnDemand(subscribe, r.keys.tool_detections, "detections", r.node._enqueue)
        deliver = st.deliver
        st.deliver = lambda tag, item: None if tag == "detections" and status[-1:] != [True] \
            else deliver(tag, item)  # type: ignore[method-assign]
        start(r, st)
        assert st.run(lambda: r.state in (S.DONE, S.FAULT, S.IDLE), 200) and r.state == S.DONE, r.last_error
        assert [(on, s) for on, s, _ in seen] == [(True, S.PICK_SWAB), (False, S.PICK_SWAB),
                                                  (True, S.GO_TO_PATIENT), (False, S.GO_TO_PATIENT),
                                                  (True, S.INTO_TUBE), (False, S.INTO_TUBE)]
        assert all(w == "a detections frame" for on, _, w in seen if on)
        assert status[-1] is False and not r.detections.active
    finally:
        r.detections.close()
        listener.undeclare()
        pub.undeclare()
        other.close()
