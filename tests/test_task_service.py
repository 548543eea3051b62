"""The task runner as a process over Zenoh: its heartbeat on the bus, and a kill -9 leaves no row `running`."""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import pytest

from services.common.bus import request
from services.common.keys import Keys
from services.common.messages import decode
from services.interfaces.safety import Heartbeat
from services.interfaces.task import Start, TaskReply

from .stack_util import config_dir

pytestmark = pytest.mark.integration


def _rows(db: Path) -> list[tuple]:
    with sqlite3.connect(db) as c:
        return c.execute("SELECT run_id, outcome, step, failure_reason FROM runs").fetchall()


def test_heartbeat_every_20_ms_and_kill_9_leaves_the_row_interrupted(tmp_path: Path, start_service, session,
                                                                      keys: Keys):
    cfg = config_dir(tmp_path)
    beats: list[tuple[float, Heartbeat]] = []
    cv = threading.Condition()

    def on_beat(s) -> None:
        with cv:
            beats.append((time.monotonic(), decode(s.payload.to_bytes(), Heartbeat)))
            cv.notify_all()

    sub = session.declare_subscriber(keys.safety_heartbeat, on_beat)
    try:
        task = start_service("task", cfg / "task.toml")
        with cv:
            assert cv.wait_for(lambda: len(beats) >= 50, 10), f"{len(beats)} heartbeats"
        t = [b[0] for b in beats[-50:]]
        period = (t[-1] - t[0]) / (len(t) - 1)
        assert 0.015 < period < 0.03 and all(b.client == "task" for _, b in beats), period
        # A run that waits in preflight (no other service is up), then the runner dies by SIGKILL.
        rep = request(session, keys.task_cmd, Start(id="k1", stamp_ns=time.time_ns(), seq=0, sample_id="S1",
                                                     patient_id="P1"), TaskReply)
        assert rep.accepted, rep.reason
        (row,) = _rows(tmp_path / "ledger.sqlite")
        assert row[1] == "running"
        task.kill()
        assert _rows(tmp_path / "ledger.sqlite")[0][1] == "running"  # what a crash leaves
        with cv:
            n = len(beats)
            assert not cv.wait_for(lambda: len(beats) > n, 0.3), "heartbeats from a dead runner"
        start_service("task", cfg / "task.toml")
        ((run_id, outcome, step, reason),) = _rows(tmp_path / "ledger.sqlite")
        assert run_id == rep.state.run_id and outcome == "interrupted" and step == "preflight"
        assert "the task runner stopped during step preflight" in reason and "start-up" in reason, reason
    finally:
        sub.undeclare()
