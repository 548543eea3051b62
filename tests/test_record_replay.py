"""Replay over a real router: nothing dropped at full speed, order kept, timing, tokens, queries, filters."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from services.common.bus import zenoh_config
from services.common.keys import Keys
from services.common.messages import encode
from services.interfaces.safety import Heartbeat
from services.record.cli import main as cli_main
from services.record.reader import read_recording
from services.record.recorder import McapSink
from services.record.replay import Replayer
from services.record.schemas import LIVELINESS, QUERY, SAMPLE

ROOT = Path(__file__).resolve().parents[1]


def hb(i: int, stamp: int) -> bytes:
    return encode(Heartbeat(stamp_ns=stamp, seq=i, client="task"))


@pytest.fixture
def replay_session(endpoint: str):
    s = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[endpoint]))
    try:
        yield s
    finally:
        s.close()


class Collector:
    """Counts samples under a key expression in arrival order; `wait(n)` blocks until n arrived."""

    def __init__(self, session: zenoh.Session, expr: str) -> None:
        self.got: list[tuple[str, bytes, float]] = []
        self.cv = threading.Condition()
        self.sub = session.declare_subscriber(expr, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        with self.cv:
            self.got.append((str(s.key_expr), s.payload.to_bytes(), time.perf_counter()))
            self.cv.notify_all()

    def prime(self, pub_session: zenoh.Session, key: str) -> None:
        """Put a marker until it arrives, then forget it: the route from `pub_session` is then live.

        A publisher's matching status can turn true before the router forwards to this subscriber,
        which once cost the first replayed sample.
        """
        for _ in range(50):
            pub_session.put(key, b"prime")
            with self.cv:
                if self.cv.wait_for(lambda: any(g[1] == b"prime" for g in self.got), 0.2):
                    break
        with self.cv:
            assert any(g[1] == b"prime" for g in self.got), "no route to the collector"
            self.got.clear()

    def wait(self, n: int, timeout: float = 20.0) -> list[tuple[str, bytes, float]]:
        with self.cv:
            self.cv.wait_for(lambda: len(self.got) >= n, timeout)
            return list(self.got)


def test_fast_replay_drops_nothing_and_keeps_order(tmp_path: Path, session: zenoh.Session,
                                                   replay_session: zenoh.Session, keys: Keys) -> None:
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), np.uint8)
    frame = cv2.imencode(".jpg", img)[1].tobytes()
    p = tmp_path / "big.mcap"
    sink = McapSink(p)
    sent = []
    for i in range(20_000):
        key = keys.safety_heartbeat if i % 2 else keys.task_state
        data = hb(i, 1000 + i)
        if i % 1000 == 500:
            key, data = keys.tool_camera_frame, frame[:-2] + i.to_bytes(2, "big")
        sink.write(SAMPLE, key, data, recv_ns=10_000 + i)
        sent.append((key, data))
        if i % 500 == 499:
            sink.flush()
    sink.close()
    col = Collector(session, keys.everything)
    with Replayer(p, replay_session, fast=True) as rp:
        assert rp.wait_matching(5.0) == []
        t = time.perf_counter()
        st = rp.run()
        got = col.wait(len(sent))
        dt = time.perf_counter() - t
    print(f"\nfast replay: {len(got)}/{len(sent)} samples ({sum(k == keys.tool_camera_frame for k, _ in sent)} "
          f"640x480 JPEG frames of {len(frame)} B) in {dt:.2f} s")
    assert st.published == len(sent)
    assert [(k, d) for k, d, _ in got] == sent  # all of them, in the recorded global order


def _spaced(tmp_path: Path, keys: Keys, n: int, step_ns: int) -> tuple[Path, list[int]]:
    p = tmp_path / "spaced.mcap"
    sink = McapSink(p)
    times = [i * step_ns for i in range(n)]
    for i, t in enumerate(times):
        sink.write(SAMPLE, keys.safety_heartbeat, hb(i, 5_000 + t), recv_ns=1_000_000 + t)
    sink.close()
    return p, times


@pytest.mark.parametrize(("speed", "timebase"), [(1.0, "log"), (10.0, "log"), (1.0, "publish")])
def test_timing_follows_the_recording(tmp_path: Path, session: zenoh.Session, replay_session: zenoh.Session,
                                      keys: Keys, speed: float, timebase: str) -> None:
    n, step = 40, 10_000_000  # 40 samples 10 ms apart: 0.39 s at 1x
    p, times = _spaced(tmp_path, keys, n, step)
    col = Collector(session, keys.safety_heartbeat)
    col.prime(replay_session, keys.safety_heartbeat)
    with Replayer(p, replay_session, speed=speed, timebase=timebase) as rp:
        assert rp.wait_matching(5.0) == []
        st = rp.run()
        got = col.wait(n)
    assert len(got) == n
    arrival = [g[2] - got[0][2] for g in got]
    err_ms = [abs(a - t * 1e-9 / speed) * 1e3 for a, t in zip(arrival, times, strict=True)]
    tm = st.timing()
    print(f"\n{speed}x ({timebase}): arrival error mean {sum(err_ms) / n:.3f} ms, max {max(err_ms):.3f} ms; "
          f"publish lateness mean {tm['mean_ms']:.3f} ms, max {tm['max_ms']:.3f} ms")
    assert max(err_ms) < 25.0
    assert st.duration_s == pytest.approx(times[-1] * 1e-9 / speed, abs=0.05)


def test_liveliness_tokens_and_queries_are_replayed(tmp_path: Path, session: zenoh.Session,
                                                    replay_session: zenoh.Session, keys: Keys) -> None:
    p = tmp_path / "lq.mcap"
    sink = McapSink(p)
    ev = lambda k: json.dumps({"key": keys.alive(k), "kind": "put"}).encode()  # noqa: E731
    sink.write(LIVELINESS, keys.alive("motors"), ev("motors"))
    sink.write(LIVELINESS, keys.alive("vision"), ev("vision"))
    sink.write(QUERY, keys.task_cmd, b'{"cmd":"status","id":"q1","stamp_ns":1,"seq":0}')
    sink.write(LIVELINESS, keys.alive("motors"), ev("motors").replace(b"put", b"delete"))
    sink.close()
    seen: list[tuple[str, str]] = []
    cv = threading.Condition()

    def on_alive(s: zenoh.Sample) -> None:
        with cv:
            seen.append((str(s.key_expr).rsplit("/", 1)[-1], str(s.kind)))
            cv.notify_all()

    asked: list[bytes] = []
    q = session.declare_queryable(keys.task_cmd, lambda qq: (asked.append(qq.payload.to_bytes()),
                                                             qq.reply(keys.task_cmd, b"ok"), qq.drop()))
    sub = session.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True)
    try:
        # A probe token from the replaying session proves the subscriber's declaration has arrived.
        probe = replay_session.liveliness().declare_token(keys.alive("probe"))
        with cv:
            assert cv.wait_for(lambda: ("probe", "SampleKind.PUT") in seen, 5.0)
        probe.undeclare()
        with cv:
            assert cv.wait_for(lambda: ("probe", "SampleKind.DELETE") in seen, 5.0)
            seen.clear()
        with Replayer(p, replay_session, queries=True) as rp:
            st = rp.run()
            with cv:
                assert cv.wait_for(lambda: len(seen) >= 3, 5.0), seen
            assert st.queries == 1 and st.query_replies == 1
            assert asked == [b'{"cmd":"status","id":"q1","stamp_ns":1,"seq":0}']
            put, delete = "SampleKind.PUT", "SampleKind.DELETE"
            assert seen[:3] == [("motors", put), ("vision", put), ("motors", delete)]
        # vision was still alive at the end of the recording: its token goes with close()
        with cv:
            assert cv.wait_for(lambda: len(seen) >= 4, 5.0), seen
        assert seen[3] == ("vision", delete)
    finally:
        sub.undeclare()
        q.undeclare()


def test_filters_prefix_and_per_message_acknowledgement(tmp_path: Path, session: zenoh.Session,
                                                        replay_session: zenoh.Session, keys: Keys) -> None:
    p = tmp_path / "f.mcap"
    sink = McapSink(p)
    for i in range(30):
        key = (keys.safety_heartbeat, keys.task_state, keys.tool_force)[i % 3]
        sink.write(SAMPLE, key, hb(i, 100 + i), recv_ns=1000 + i)
    sink.close()
    res = read_recording(p)
    rp = Replayer(res, replay_session, only=["safety/**", "swab/task/state"], exclude=["task/**"], fast=True)
    assert {m.topic for m in rp.messages} == {keys.safety_heartbeat}
    other = Keys("replayed")
    col = Collector(session, other.everything)
    with Replayer(res, replay_session, exclude=["tool/**"], prefix="replayed", fast=True) as rp:
        assert rp.wait_matching(5.0) == []
        for i, m in enumerate(rp):  # lockstep: each sample is seen by the consumer before the next goes out
            got = col.wait(i + 1, 5.0)
            assert len(got) == i + 1 and got[-1][1] == m.data and got[-1][0] == rp.key(m.topic)
    assert {k for k, _, _ in col.got} == {other.safety_heartbeat, other.task_state}
    assert len(col.got) == 20


def test_cli_replays_what_a_truncated_file_holds(tmp_path: Path, endpoint: str, session: zenoh.Session,
                                                 keys: Keys, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "t.mcap"
    sink = McapSink(p)
    for i in range(100):
        sink.write(SAMPLE, keys.safety_heartbeat, hb(i, 100 + i), recv_ns=1000 + i)
        if i % 10 == 9:
            sink.flush()
    sink.close()
    data = p.read_bytes()
    p.write_bytes(data[:len(data) // 2])
    n = len(read_recording(p).messages)
    assert 0 < n < 100
    col = Collector(session, keys.everything)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rc = cli_main(["replay", str(p), "--fast", "--connect", endpoint])
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
    assert rc == 1
    assert len(col.wait(n, 5.0)) == n
    err = capsys.readouterr().err
    assert "truncated" in err or "without a footer" in err
    (tmp_path / "x.mcap").write_text("hello")
    assert cli_main(["replay", str(tmp_path / "x.mcap"), "--connect", endpoint]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
