"""The recorder over a real router: what it writes, and what a kill -9 costs."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from services.common.bus import wait_alive, zenoh_config
from services.common.keys import Keys
from services.common.messages import encode
from services.interfaces.platform import BaseCmd, BaseRequest
from services.interfaces.safety import Heartbeat
from services.record.cli import main as cli_main
from services.record.reader import read_recording
from services.record.recorder import CHUNK_SIZE, Recorder

ROOT = Path(__file__).resolve().parents[1]
CLIENT = ROOT / "configs/zenoh/client.json5"
BLOCK = zenoh.CongestionControl.BLOCK


def hb(i: int) -> bytes:
    return encode(Heartbeat(stamp_ns=time.time_ns(), seq=i, client="task"))


def jpeg(i: int) -> bytes:
    img = np.zeros((480, 640, 3), np.uint8)
    cv2.putText(img, str(i), (100, 240), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def wait_written(session: zenoh.Session, keys: Keys, n: int, timeout: float = 10.0) -> dict:
    """Ask the recorder's status queryable to answer once it has written `n` messages."""
    for rep in session.get(f"{keys.prefix}/record/status?received={n};timeout={timeout}", timeout=timeout + 2):
        assert rep.ok is not None
        return json.loads(rep.ok.payload.to_bytes())
    raise AssertionError("no status reply from the recorder")


@pytest.fixture
def rec_session(endpoint: str):
    s = zenoh.open(zenoh_config(CLIENT, connect=[endpoint]))
    try:
        yield s
    finally:
        s.close()


def test_records_samples_liveliness_queries_and_frames(
    rec_session: zenoh.Session, session: zenoh.Session, keys: Keys, tmp_path: Path,
) -> None:
    path = tmp_path / "s.mcap"
    rec = Recorder(rec_session, path, prefix=keys.prefix)
    replies = session.declare_queryable(keys.base_cmd, lambda q: (q.reply(keys.base_cmd, b"pong"), q.drop()))
    try:
        rec.start()
        assert not wait_alive(session, [keys.alive("recorder")], 5.0)
        token = session.liveliness().declare_token(keys.alive("motors"))
        pub = session.declare_publisher(keys.safety_heartbeat, congestion_control=BLOCK)
        sent = [hb(i) for i in range(300)]
        for data in sent:
            pub.put(data)
        frames = [jpeg(i) for i in range(3)]
        cam = session.declare_publisher(keys.tool_camera_frame, congestion_control=BLOCK)
        for f in frames:
            cam.put(f)
        # A request still gets its reply while the recorder's (silent) queryable sees the query.
        got = [r.ok.payload.to_bytes() for r in session.get(keys.base_cmd, payload=STATUS_REQ, timeout=2)
               if r.ok is not None]
        assert got == [b"pong"]
        token.undeclare()
        st = wait_written(session, keys, 300 + 3 + 1 + 2)
        assert st["written"] >= 306 and st["dropped"] == 0
    finally:
        replies.undeclare()
        stats = rec.stop()
    assert stats.dropped == 0 and stats.written == stats.received
    res = read_recording(path)
    assert res.ok and res.complete, res.errors
    by = {}
    for m in res.messages:
        by.setdefault((m.kind, m.topic), []).append(m)
    assert [m.data for m in by["sample", keys.safety_heartbeat]] == sent
    m0 = by["sample", keys.safety_heartbeat][0]
    assert m0.publish_time == json.loads(sent[0])["stamp_ns"] and m0.log_time >= m0.publish_time
    assert [m.data for m in by["sample", keys.tool_camera_frame]] == frames
    assert by["sample", keys.tool_camera_frame][0].encoding == "jpeg"
    assert [json.loads(m.data)["kind"] for m in by["liveliness", keys.alive("motors")]] == ["put", "delete"]
    assert [m.data for m in by["query", keys.base_cmd]] == [STATUS_REQ]
    assert ("liveliness", keys.alive("recorder")) not in by
    assert res.recorder["prefix"] == "swab" and json.loads(res.recorder["keys"]) == ["swab/**"]
    chans = {c.topic: c for c in res.channels.values() if c.kind == "sample"}
    assert chans[keys.safety_heartbeat].schema_encoding == "jsonschema"
    assert chans[keys.tool_camera_frame].schema_name == ""


STATUS_REQ = encode(BaseRequest(id="q1", stamp_ns=1, seq=0, cmd=BaseCmd.STATUS))


def _start_cli(endpoint: str, path: Path, log: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "services.record.cli", "record", "-o", str(path), "--connect", endpoint,
           "--log-level", "INFO"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT)


def test_kill_9_loses_at_most_the_open_chunk(endpoint: str, session: zenoh.Session, keys: Keys, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    path, log = tmp_path / "k.mcap", tmp_path / "rec.log"
    proc = _start_cli(endpoint, path, log)
    try:
        assert not wait_alive(session, [keys.alive("recorder")], 15.0), log.read_text()
        pub = session.declare_publisher(keys.safety_heartbeat, congestion_control=BLOCK)
        n = 5000
        sent = [hb(i) for i in range(n)]
        for data in sent:
            pub.put(data)
        wait_written(session, keys, n)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    res = read_recording(path)
    got = [m.data for m in res.messages if m.topic == keys.safety_heartbeat]
    lost = n - len(got)
    per_chunk = CHUNK_SIZE // (min(len(d) for d in sent) + 31) + 1
    with capsys.disabled():
        print(f"\nkill -9 after {n} heartbeats: recovered {len(got)}, lost {lost} "
              f"(one chunk holds <= {per_chunk}); reader: {res.summary()}")
    assert got == sent[:len(got)]
    assert lost <= per_chunk
    assert not res.complete and any("footer" in e or "truncated" in e for e in res.errors)
    assert cli_main(["replay", str(path), "--check"]) == 1  # a clear message, exit code 1, no traceback


def test_cli_record_stops_cleanly_on_sigterm(endpoint: str, session: zenoh.Session, keys: Keys,
                                             tmp_path: Path) -> None:
    path, log = tmp_path / "t.mcap", tmp_path / "rec.log"
    proc = _start_cli(endpoint, path, log)
    try:
        assert not wait_alive(session, [keys.alive("recorder")], 15.0), log.read_text()
        session.put(keys.safety_estop, b"{}", congestion_control=BLOCK)
        wait_written(session, keys, 1)
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(10)
    assert rc == 0, log.read_text()
    res = read_recording(path)
    assert res.complete and [m.topic for m in res.messages if m.kind == "sample"] == [keys.safety_estop]
    assert res.invalid == 1  # `{}` is not an EStop: recorded as sent, flagged by the reader
