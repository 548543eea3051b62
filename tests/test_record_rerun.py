"""`swab replay --to-rerun`: a recording becomes an .rrd with the live monitor's entities and rows."""

from __future__ import annotations

import collections
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.common.messages import encode
from services.interfaces.safety import Heartbeat
from services.interfaces.task import TaskState
from services.record.cli import main as cli_main
from services.record.recorder import McapSink
from services.record.schemas import SAMPLE

handlers = pytest.importorskip("services.monitor.handlers")
rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402


def rrd_rows(path: Path) -> dict[str, int]:
    rows: collections.Counter[str] = collections.Counter()
    for chunk in RrdReader(path).stream().to_chunks():
        p = str(chunk.entity_path).lstrip("/")
        if not p.startswith("__"):
            rows[p] += chunk.num_rows
    return dict(rows)


def test_to_rerun_matches_the_live_monitor(tmp_path: Path) -> None:
    samples = []
    for i in range(20):
        st = TaskState(stamp_ns=10**18 + i * 10**8, seq=i, state="idle" if i < 10 else "preflight", step=0,
                       n_steps=1, progress=0.0)
        samples.append(("task/state", encode(st), 10**18 + i * 10**8))
    frame = cv2.imencode(".jpg", np.zeros((480, 640, 3), np.uint8))[1].tobytes()
    samples.append(("tool/camera/frame", frame, 10**18 + 3 * 10**9))
    samples.append(("safety/heartbeat", encode(Heartbeat(stamp_ns=1, seq=0, client="task")), 10**18 + 4 * 10**9))
    p = tmp_path / "s.mcap"
    sink = McapSink(p)
    for suffix, data, t in samples:
        sink.write(SAMPLE, f"swab/{suffix}", data, recv_ns=t)
    sink.close()
    out = tmp_path / "out.rrd"
    assert cli_main(["replay", str(p), "--to-rerun", str(out)]) == 0
    # Reference: the same samples through the monitor's own logger.
    ref_path = tmp_path / "ref.rrd"
    rec = rr.RecordingStream("cruciswab")
    rec.set_sinks(rr.FileSink(str(ref_path)))
    lg = handlers.MonitorLogger(rec)
    for suffix, data, t in samples:
        lg.log_sample(suffix, data, t)
    rec.flush()
    rec.disconnect()
    got, ref = rrd_rows(out), rrd_rows(ref_path)
    assert {k: v for k, v in got.items() if k in ref} == ref
    # The camera is a pinhole under the tip (world/robot/tip/camera), its image a child of it.
    assert any("camera" in k for k in got) and any(k.startswith("task") for k in got)
