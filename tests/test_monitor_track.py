"""The monitor draws tool/track (each object's point coloured by its state, its velocity, its state changes) and
subscribes to it only while the task samples, so watching never makes the tool head track."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rerun as rr
import zenoh

from services.common.bus import matching
from services.common.messages import encode
from services.interfaces.task import TaskState, TaskStateName
from services.interfaces.toolhead import Track, TrackState
from services.monitor.handlers import MonitorLogger
from services.monitor.track import TRACK_STATES

from .test_monitor import put, wait_logged
from .test_monitor_scene import VIEW, column, rows

FRAME_NS = 33_333_333


def track(i: int, state: TrackState, obj: str = "patient") -> Track:
    pose = np.eye(4)
    pose[:3, 3] = [1.0 * i, 2.0, 150.0]
    return Track(stamp_ns=1_000_000_000 + i * FRAME_NS, seq=i, object_id=obj, frame_stamp_ns=i * FRAME_NS,
                 measured_stamp_ns=i * FRAME_NS, state=state, pose_base=pose.reshape(-1).tolist(),
                 velocity_mm_s=[30.0, 0.0, 0.0], position_std_mm=0.2, age_s=0.03, tracked_s=1.0)


def test_tracks_are_drawn_at_10_hz_per_object_each_state_change_at_once_a_lost_one_once(tmp_path):
    path = tmp_path / "track.rrd"
    rec = rr.RecordingStream("cruciswab-test", recording_id="track")
    rec.set_sinks(rr.FileSink(str(path)))
    lg = MonitorLogger(rec, VIEW)
    states = [TrackState.TRACKING] * 30 + [TrackState.COASTING] * 3 + [TrackState.LOST] * 3
    for i, st in enumerate(states):  # 30 Hz, as the tool head publishes
        assert lg.log_sample("tool/track", encode(track(i, st)), 0)
        assert lg.log_sample("tool/track", encode(track(i, TrackState.LOST, "tube_rack")), 0)
    rec.flush()
    rec.disconnect()
    r = rows(path)
    # tracking: frames 0, 3, ..., 27 (10 Hz); coasting at frame 30 and lost at 33, each at once
    assert r["world/robot/track/patient"] == 12
    assert r["world/robot/track/patient/velocity"] == 12
    assert [s for (s,) in column(path, "tool/track/patient", "StateChange:state")] == ["tracking", "coasting", "lost"]
    assert r["world/robot/track/tube_rack"] == 1  # a lost track (its last pose, repeated) drawn once
    assert len(column(path, "tool/track/tube_rack", "StateChange:state")) == 1


def _state(session: zenoh.Session, keys, state: TaskStateName, i: int) -> None:
    put(session, keys.task_state, encode(TaskState(stamp_ns=time.time_ns(), seq=i, state=state, step=0, n_steps=9,
                                                   progress=0.0)))


def _wait_matching(pub: zenoh.Publisher, want: bool, timeout_s: float = 10.0) -> None:
    ev = threading.Event()
    listener = pub.declare_matching_listener(lambda st: ev.set() if bool(st.matching) == want else None)
    try:
        assert matching(pub) == want or ev.wait(timeout_s), f"matching never became {want}"
    finally:
        listener.undeclare()


@pytest.mark.integration
def test_the_monitor_subscribes_to_tool_track_only_while_the_task_samples(start_service, session, keys, tmp_path):
    assert {TaskStateName.SAMPLE, TaskStateName.RETRACT} == TRACK_STATES
    start_service("monitor", extra=["--save", str(tmp_path / "m.rrd"), "--no-serve", "--no-spawn"])
    pub = session.declare_publisher(keys.tool_track, congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        _state(session, keys, TaskStateName.GO_TO_PATIENT, 0)
        wait_logged(session, {"task/state": 1})
        assert not matching(pub)  # the monitor is up and has seen the state: no subscriber
        _state(session, keys, TaskStateName.SAMPLE, 1)
        _wait_matching(pub, True)
        for i in range(6):
            pub.put(encode(track(i * 3, TrackState.TRACKING)))  # 10 Hz stamps: each one drawn
        wait_logged(session, {"tool/track": 6})
        _state(session, keys, TaskStateName.RETRACT, 2)
        _state(session, keys, TaskStateName.INTO_TUBE, 3)
        _wait_matching(pub, False)
    finally:
        pub.undeclare()
