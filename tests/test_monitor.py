"""The Rerun monitor as a process: synthetic bus traffic in, an .rrd out, read back with RrdReader."""

from __future__ import annotations

import collections
import re
import socket
import threading
import time
import tomllib
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import tomli_w
import zenoh
from rerun.chunk import RrdReader

from services.common.bus import matching
from services.common.messages import decode, encode
from services.interfaces.kinematics import IkRequest, KinematicsState
from services.interfaces.monitor import MonitorStats
from services.interfaces.motors import MotorReading, MotorState, MotorStatus
from services.interfaces.task import TaskEvent, TaskEventKind, TaskState, TaskStateName
from services.interfaces.toolhead import Detection, Detections, ForceReading, FrameHeader, SuctionState
from services.monitor.handlers import MonitorLogger, log_sample
from services.monitor.layout import static_scene
from services.robot_model import model as m
from services.robot_model.robot import load_model

from .conftest import ROOT

pytestmark = pytest.mark.integration

MODEL = load_model(ROOT / "configs/robot.toml")
CABLES = [f"c{i}" for i in range(1, 9)]
N = 60  # robot and motor states published (and expected in the .rrd)
TASK_STATES = [TaskStateName.IDLE, TaskStateName.PREFLIGHT, TaskStateName.PICK_SWAB, TaskStateName.GO_TO_PATIENT]

STATION = """
[robot_base]
position_mm = [0.0, 0.0, 0.0]
[swab_holder]
position_mm = [120.0, 0.0, 40.0]
size_mm = [40.0, 20.0, 30.0]
rpy_deg = [0.0, 0.0, 90.0]
[[tubes]]
name = "t1"
position_mm = [0.0, 120.0, 30.0]
radius_mm = 6.0
"""


def kin_state(i: int, stamp_ns: int) -> KinematicsState:
    alpha = np.array([0.3, -0.4, 0.5, 0.2]) * np.sin(0.1 * i)
    pts, idx = m.backbone(MODEL, alpha, 8)
    held = i >= N // 2
    return KinematicsState(
        stamp_ns=stamp_ns, seq=i, source_seq=i, alpha_rad=alpha.tolist(),
        cable_mm=m.cable_lengths(MODEL, alpha).tolist(), tip_pose=m.fk(MODEL, alpha).reshape(-1).tolist(),
        tool_pose=m.tool_pose(MODEL, alpha, held).reshape(-1).tolist(), backbone_mm=pts.tolist(),
        section_end_index=[int(j) for j in idx[1:]], cable_residual_mm=0.0,
    )


def motor_state(i: int, stamp_ns: int) -> MotorState:
    alpha = np.array([0.3, -0.4, 0.5, 0.2]) * np.sin(0.1 * i)
    cables = m.cable_lengths(MODEL, alpha)
    motors = [
        MotorReading(name=f"m{k}", cable=CABLES[k], position_steps=int(c * 100), cable_mm=float(c),
                     velocity_mm_s=0.0, target_mm=float(c), following_error_mm=0.01 * k)
        for k, c in enumerate(cables)
    ]
    return MotorState(stamp_ns=stamp_ns, seq=i, status=MotorStatus.MOVING, homed=True, motors=motors)


def task_state(i: int, stamp_ns: int) -> TaskState:
    return TaskState(stamp_ns=stamp_ns, seq=i, state=TASK_STATES[i], step=i, n_steps=10, progress=i / 10)


def jpeg() -> bytes:
    img = np.zeros((48, 64, 3), np.uint8)
    cv2.rectangle(img, (10, 10), (40, 30), (0, 255, 0), -1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def put(session: zenoh.Session, key: str, payload: bytes) -> None:
    # BLOCK: a burst must not be dropped by Zenoh's default congestion control (DROP) when a link is busy.
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def stats(session: zenoh.Session, prefix: str = "swab") -> MonitorStats:
    replies = [r for r in session.get(f"{prefix}/monitor/stats", timeout=2.0) if r.ok is not None]
    assert replies, "no reply from monitor/stats"
    return decode(replies[0].ok.payload.to_bytes(), MonitorStats)


def wait_logged(session: zenoh.Session, want: dict[str, int], timeout: float = 10.0) -> MonitorStats:
    """Ask the monitor what it has logged until every key reaches its count (a condition, not a sleep)."""
    deadline = time.monotonic() + timeout
    while True:
        st = stats(session)
        if all(st.samples.get(k, 0) >= n for k, n in want.items()):
            return st
        assert time.monotonic() < deadline, f"monitor logged {st.samples}, want {want}"


def wait_matching(pub: zenoh.Publisher, timeout: float = 10.0) -> None:
    """Until a subscriber matches `pub` (the monitor's, through the router): a condition, not a sleep."""
    ev = threading.Event()
    listener = pub.declare_matching_listener(lambda st: ev.set() if st.matching else None)
    try:
        assert matching(pub) or ev.wait(timeout), f"no subscriber on {pub.key_expr}"
    finally:
        listener.undeclare()


def rrd_rows(path: Path) -> dict[str, int]:
    rows: collections.Counter[str] = collections.Counter()
    for chunk in RrdReader(path).stream().to_chunks():
        rows[str(chunk.entity_path).lstrip("/")] += chunk.num_rows
    return dict(rows)


def every_sample(tmp_path: Path) -> Path:
    """configs/monitor.toml without the per-stream rates: every sample of a burst reaches the monitor."""
    data = tomllib.loads((ROOT / "configs/monitor.toml").read_text())
    data["monitor"]["rates"] = {}
    path = tmp_path / "monitor-all.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def test_monitor_records_everything_to_rrd(start_service, session, keys, tmp_path):
    out = tmp_path / "run" / "monitor.rrd"
    sp = start_service("monitor", every_sample(tmp_path),
                       extra=["--save", str(out), "--no-serve", "--no-spawn", "--recording-id", "test-run"])
    t0 = time.time_ns()
    frame = jpeg()
    for i in range(N):
        stamp = t0 + i * 10_000_000
        put(session, keys.motors_state, encode(motor_state(i, stamp)))
        put(session, keys.kinematics_state, encode(kin_state(i, stamp)))
    for i in range(len(TASK_STATES)):
        put(session, keys.task_state, encode(task_state(i, t0 + i)))
    ik_req = encode(IkRequest(id="ik-1", stamp_ns=t0, seq=0, target_mm=[10.0, 20.0, 180.0],
                              direction=[0.0, 0.0, 1.0])).decode()
    events = [
        TaskEvent(stamp_ns=t0, seq=0, kind=TaskEventKind.TRANSITION, source=TaskStateName.IDLE,
                  dest=TaskStateName.PREFLIGHT, trigger="start"),
        TaskEvent(stamp_ns=t0 + 1, seq=1, kind=TaskEventKind.COMMAND, key="swab/kinematics/ik",
                  request=ik_req, reply="{}"),
    ]
    for ev in events:
        put(session, keys.task_events, encode(ev))
    header = FrameHeader(stamp_ns=t0 + 5, seq=0, frame_seq=7, width_px=64, height_px=48, camera="sim")
    session.put(keys.tool_camera_frame, frame, attachment=encode(header),
                congestion_control=zenoh.CongestionControl.BLOCK)
    put(session, keys.tool_force, b"not json")  # counted as invalid, never fatal
    put(session, keys.tool_force, encode(ForceReading(stamp_ns=t0, seq=0, force_n=0.25)))
    put(session, keys.tool_suction_state, encode(SuctionState(stamp_ns=t0, seq=0, pressure_kpa=-42.0, sealed=True,
                                                              pump_on=True, vent_open=False)))
    det = Detection(object_id="swab_holder", marker_id=0, pose_base=np.eye(4).reshape(-1).tolist(),
                    pose_camera=np.eye(4).reshape(-1).tolist(), reprojection_error_px=0.3, range_mm=100.0)
    dets = encode(Detections(stamp_ns=t0, seq=0, frame_stamp_ns=t0, frame_seq=7, tip_stamp_ns=t0, camera="sim",
                             detections=[det]))
    # The overlays come from the viewers' copy: the monitor does not subscribe to the full-rate stream, so
    # the tool head detects at the camera rate only for the task runner (services/vision/service.py).
    view_pub = session.declare_publisher(keys.tool_detections_view, congestion_control=zenoh.CongestionControl.BLOCK)
    full_pub = session.declare_publisher(keys.tool_detections, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        wait_matching(view_pub)
        assert not matching(full_pub)
        full_pub.put(dets)  # nobody subscribed: never logged
        view_pub.put(dets)
    finally:
        view_pub.undeclare()
        full_pub.undeclare()

    st = wait_logged(session, {"motors/state": N, "kinematics/state": N, "task/state": len(TASK_STATES),
                               "task/events": len(events), "tool/camera/frame": 1, "tool/force": 1,
                               "tool/suction/state": 1, "tool/detections/view": 1})
    assert st.dropped_inbox == 0 and st.save == str(out) and st.invalid == {"tool/force": 1}
    assert "tool/detections" not in st.samples
    assert sp.stop() == 0, sp.output()
    log_text = sp.output()
    assert re.search(r"monitor: stopped: logged \d+ samples", log_text), log_text

    assert RrdReader(out).recordings()[0].recording_id == "test-run"
    assert RrdReader(out).blueprints(), "the blueprint is in the file"
    rows = rrd_rows(out)
    assert rows["world/robot/sheets"] == len(range(0, N, 7))  # 100 Hz states, the body at most 15 Hz: every 7th
    assert rows["world/robot/tip"] == N + 1 and rows["world/robot/tool"] == N + 1  # + the static axes
    # The swab as the kinematics' tool point says: held from N // 2 on (logged once, on the change).
    assert rows["world/robot/tip/swab"] == 1
    # Eight series per plot entity (named c1..c8 by a static SeriesLines row).
    assert rows["plots/cable_mm"] == N + 1 and rows["plots/following_error_mm"] == N + 1
    chunks = {str(c.entity_path): c for c in RrdReader(out).stream().to_chunks()}
    for entity in ("/plots/cable_mm", "/plots/following_error_mm"):
        batch = next(c for c in RrdReader(out).stream().to_chunks()
                     if str(c.entity_path) == entity and not c.is_static).to_record_batch()
        widths = {len(v) for v in batch.column("Scalars:scalars").to_pylist()}
        assert widths == {len(CABLES)}, (entity, widths)
    assert rows["motors/status"] == 1  # a state timeline: one row per change
    assert rows["task/state"] == len(TASK_STATES) and rows["task/state_index"] == len(TASK_STATES)
    assert rows["task/events"] == len(events)
    assert rows["world/robot/targets"] == 1 and rows["world/robot/targets/direction"] == 1
    assert rows["world/robot/tip/camera/image"] == 1
    assert rows["world/robot/tip/camera/detections"] == 1
    assert rows["plots/force/tip_n"] == 1 and rows["plots/suction/pressure_kpa"] == 1
    assert rows["world/robot/fiducials"] == 1
    # The station from configs/station.toml, and the robot base placed at its home pose in the world.
    for obj in ("holder", "rack", "patient", "patient/target", "rack/tubes", "holder/slots", "stage_poses"):
        assert rows[f"world/station/{obj}"] == 1, obj
    assert rows["world/robot"] == 1
    assert rows["monitor/log"] == 1

    # The source timeline carries the message stamps (the camera frame: its header's).
    assert {"source", "log_time"} <= set(chunks["/world/robot/sheets"].timeline_names)
    src = chunks["/world/robot/tip/camera/image"].to_record_batch().column("source").cast(pa.int64()).to_pylist()
    assert src == [t0 + 5]


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp) listening on `port`."""
    out = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and state == "0A":
            out.append(addr)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_without_any_viewer_never_stalls(start_service, session, keys, tmp_path):
    """--serve with no viewer connected: logging and shutdown are as fast as with a file alone; loopback only."""
    grpc, web = _free_port(), _free_port()
    out = tmp_path / "served.rrd"
    sp = start_service("monitor", every_sample(tmp_path), extra=["--save", str(out), "--serve", "--grpc-port",
                                                                 str(grpc), "--web-port", str(web)])
    assert _listening(grpc) == ["0100007F"]  # 127.0.0.1
    t0, stamp0 = time.monotonic(), time.time_ns()
    for i in range(N):  # 100 Hz source stamps: at the monitor's max_rate_hz, none is thinned out
        put(session, keys.motors_state, encode(motor_state(i, stamp0 + i * 10_000_000)))
    wait_logged(session, {"motors/state": N})
    assert time.monotonic() - t0 < 5.0
    deadline = time.monotonic() + 10.0
    while not _listening(web):
        assert time.monotonic() < deadline, "web viewer never listened"
    assert _listening(web) == ["0100007F"]
    t1 = time.monotonic()
    assert sp.stop() == 0, sp.output()
    assert time.monotonic() - t1 < 4.0, "shutdown waited on a viewer"
    pid = int(re.search(r"web viewer started \(pid (\d+)\)", sp.output()).group(1))
    assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    assert rrd_rows(out)["plots/cable_mm"] == N + 1  # + its static series style


def test_rates_thin_state_streams_before_python_never_events(start_service, session, keys, tmp_path):
    """[monitor.rates]: a burst of motor states is thinned by Zenoh to its ceiling (10 Hz by receive time) before
    the monitor sees it; the task events after it are every one logged (events are never thinned)."""
    start_service("monitor", extra=["--save", str(tmp_path / "thin.rrd"), "--no-serve", "--no-spawn"])
    stamp0 = time.time_ns()
    t0 = time.monotonic()
    for i in range(200):
        put(session, keys.motors_state, encode(motor_state(i, stamp0 + i * 10_000_000)))
    burst_s = time.monotonic() - t0
    for i in range(20):
        put(session, keys.task_events, encode(TaskEvent(stamp_ns=stamp0 + i, seq=i, kind=TaskEventKind.NOTE,
                                                        reason=f"note {i}")))
    st = wait_logged(session, {"task/events": 20, "motors/state": 1})
    # Same session and priority: the events arrived after the whole burst. At 10 Hz a burst of burst_s seconds
    # passes at most one sample per 100 ms (+ one at each end); unthinned, all 200 would be logged.
    assert 1 <= st.samples["motors/state"] <= 2 + int(burst_s * 10), (st.samples, burst_s)
    assert st.samples["task/events"] == 20 and st.decimated == 0


def test_rates_refuse_a_stream_that_is_not_periodic_state(tmp_path):
    from services.monitor.config import load_config

    data = tomllib.loads((ROOT / "configs/monitor.toml").read_text())
    data["monitor"]["rates"] = {"task/events": 1.0}
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(ValueError, match=r"not \['task/events'\]"):
        load_config(str(path))
    # Nor the full-rate detections: the monitor takes their viewers' copy (tool/detections/view), never them.
    data["monitor"]["rates"] = {"tool/detections": 5.0}
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(ValueError, match=r"not \['tool/detections'\]"):
        load_config(str(path))


def test_log_sample_for_replay_and_bad_input(tmp_path):
    """The replay entry point gives the live layout; unknown keys and bad payloads are counted, not raised."""
    path = tmp_path / "replay.rrd"
    rec = rr.RecordingStream("cruciswab-test", recording_id="replay")
    rec.set_sinks(rr.FileSink(str(path)))
    t0 = 1_700_000_000_000_000_000
    for i in range(5):
        stamp = t0 + i * 100_000_000  # 10 Hz: under the body's 15 Hz, every state is drawn
        assert log_sample(rec, "kinematics/state", encode(kin_state(i, stamp)), stamp)
    assert not log_sample(rec, "no/such/key", b"{}", t0)
    assert not log_sample(rec, "tool/detections/view", b"{}", t0)  # repeats tool/detections: logged from it
    assert not log_sample(rec, "motors/state", b'{"stamp_ns": -1}', t0)
    station = tmp_path / "station.toml"
    station.write_text(STATION)  # not the simulator's schema: shown as generic objects
    static_scene(rec, station)
    lg = MonitorLogger(rec)
    # Every key decodes with its type from the topic registry.
    lg.log_sample("tool/force", b'{"stamp_ns": 5, "seq": 0, "force_n": 0.4}', t0)
    rec.flush()
    rec.disconnect()
    rows = rrd_rows(path)
    assert rows["world/robot/sheets"] == 5
    assert rows["plots/alpha_deg"] == 5 + 1
    assert rows["plots/cable_mm"] == 1  # only its static series style
    assert rows["world/station/swab_holder"] == 1 and rows["world/station/tubes/t1"] == 1
    assert rows["plots/force/tip_n"] == 1


def test_a_body_at_rest_is_drawn_once(tmp_path):
    """Kinematics states with the angles last drawn redraw the body only at body_rest_hz (0.5 Hz; the view keeps
    the latest); the tip and tool frames are still logged per state."""
    path = tmp_path / "rest.rrd"
    rec = rr.RecordingStream("cruciswab-test", recording_id="rest")
    rec.set_sinks(rr.FileSink(str(path)))
    t0 = 1_700_000_000_000_000_000
    still = kin_state(3, t0)
    for i in range(63):  # 2.5 s at 25 Hz
        st = KinematicsState(**{f: getattr(still, f) for f in still.__struct_fields__})
        st.stamp_ns, st.seq = t0 + i * 40_000_000, i
        assert log_sample(rec, "kinematics/state", encode(st), st.stamp_ns)
    assert log_sample(rec, "kinematics/state", encode(kin_state(4, t0 + 63 * 40_000_000)), t0)
    rec.flush()
    rec.disconnect()
    rows = rrd_rows(path)
    assert rows["world/robot/sheets"] == 2 + 1  # at rest at 0 and 2.0 s (0.5 Hz), then the one that moved
    assert rows["world/robot/tip"] == 64


def test_a_stream_at_rest_is_logged_at_rest_hz_and_a_change_at_once(start_service, session, keys, tmp_path):
    """Motor states that differ only in stamp and seq are logged at rest_hz (1 Hz by their stamps); the first
    one that differs is logged at once, and so is every task event."""
    start_service("monitor", every_sample(tmp_path), extra=["--save", str(tmp_path / "rest.rrd"), "--no-serve",
                                                            "--no-spawn"])
    stamp0 = time.time_ns()
    put(session, keys.motors_state, encode(motor_state(2, stamp0 - 10**9)))
    wait_logged(session, {"motors/state": 1})  # the subscription is live: no state of the burst is lost
    still = motor_state(3, stamp0)
    for i in range(200):  # 1.99 s of states 10 ms apart: logged at 0 and 1.0 s
        put(session, keys.motors_state, encode(msgspec.structs.replace(still, stamp_ns=stamp0 + i * 10_000_000,
                                                                       seq=i)))
    put(session, keys.motors_state, encode(motor_state(4, stamp0 + 200 * 10_000_000)))  # it moved
    wait_logged(session, {"motors/state": 1 + 2 + 1})
    put(session, keys.task_events, encode(TaskEvent(stamp_ns=stamp0, seq=0, kind=TaskEventKind.NOTE, reason="x")))
    st = wait_logged(session, {"task/events": 1})  # queued behind every motor state: all of them handled
    assert st.samples["motors/state"] == 1 + 2 + 1 and st.decimated == 0, st.samples
