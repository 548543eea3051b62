"""The live monitor's batched plots (rr.send_columns) make the same rows as one rr.log per sample."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.chunk import RrdReader

from services.monitor.handlers import MonitorLogger
from services.monitor.plots import PlotBuffer

T0 = 1_700_000_000_000_000_000


def _rows(path: Path) -> dict[str, dict[str, Any]]:
    """Per plot entity: its chunks, the arrow types and the rows' source, log_time and values, in order."""
    out: dict[str, dict[str, Any]] = {}
    for c in RrdReader(path).stream().to_chunks():
        if c.is_static or not str(c.entity_path).startswith("/plots"):
            continue
        b = c.to_record_batch()
        d = out.setdefault(str(c.entity_path), {"chunks": 0, "source": [], "log_time": [], "values": []})
        d["chunks"] += 1
        d["types"] = [str(b.schema.field(f).type) for f in ("source", "log_time", "Scalars:scalars")]
        d["source"] += b.column("source").cast(pa.int64()).to_pylist()
        d["log_time"] += b.column("log_time").cast(pa.int64()).to_pylist()
        d["values"] += b.column("Scalars:scalars").to_pylist()
    return out


def _write(path: Path, batched: bool, flush_every: int = 0) -> None:
    rec = rr.RecordingStream("test", recording_id="plots")
    rec.set_sinks(rr.FileSink(str(path)))
    lg = MonitorLogger(rec, batch_plots=batched)
    for i in range(30):
        lg.time(T0 + i * 50_000_000)
        lg.plot("plots/cable_mm", [float(i + k) / 3 for k in range(8)])
        lg.scalar("plots/force/tip_n", 0.25 * i)
        lg.scalar("plots/suction/sealed", i % 2 == 0)  # a bool plots as 0 / 1
        lg.scalar("plots/sim/model_tip_error_mm", float("nan"))  # never logged
        if flush_every and (i + 1) % flush_every == 0:
            lg.flush_plots()
    lg.flush_plots()
    rec.flush()
    rec.disconnect()
    assert lg.rows["plots/cable_mm"] == 30 and "plots/sim/model_tip_error_mm" not in lg.rows


def test_batched_plots_are_the_rows_rr_log_makes(tmp_path: Path):
    _write(tmp_path / "direct.rrd", batched=False)
    _write(tmp_path / "batched.rrd", batched=True, flush_every=10)
    direct, batched = _rows(tmp_path / "direct.rrd"), _rows(tmp_path / "batched.rrd")
    assert set(direct) == set(batched) == {"/plots/cable_mm", "/plots/force/tip_n", "/plots/suction/sealed"}
    for entity, d in direct.items():
        b = batched[entity]
        assert b["types"] == d["types"] == ["timestamp[ns]", "timestamp[ns]", "list<item: double>"], entity
        assert b["source"] == d["source"] == [T0 + i * 50_000_000 for i in range(30)], entity
        assert b["values"] == d["values"], entity
        assert b["chunks"] == 3, entity  # one chunk per entity per flush
        # log_time is the wall clock when the row was taken, as rr.log stamps it (both files written now).
        assert all(0 <= t1 - t0 < 60e9 for t0, t1 in zip(d["log_time"], b["log_time"], strict=True)), entity
        assert b["log_time"] == sorted(b["log_time"]), entity
    assert batched["/plots/cable_mm"]["values"][2] == [float(2 + k) / 3 for k in range(8)]
    assert batched["/plots/suction/sealed"]["values"][:2] == [[1.0], [0.0]]


def test_a_row_of_another_width_sends_the_held_ones_first(tmp_path: Path):
    rec = rr.RecordingStream("test", recording_id="widths")
    rec.set_sinks(rr.FileSink(str(tmp_path / "w.rrd")))
    buf = PlotBuffer(rec)
    buf.add("plots/x", T0, [1.0, 2.0])
    buf.add("plots/x", T0 + 1, [3.0, 4.0])
    buf.add("plots/x", T0 + 2, 5.0)  # one series now: the two-series rows go out first
    assert buf.chunks == 1 and buf.pending == 1
    buf.flush()
    assert buf.chunks == 2 and buf.pending == 0
    buf.flush()  # nothing held: nothing sent
    assert buf.chunks == 2
    rec.flush()
    rec.disconnect()
    rows = _rows(tmp_path / "w.rrd")["/plots/x"]
    assert rows["values"] == [[1.0, 2.0], [3.0, 4.0], [5.0]]
    assert rows["source"] == [T0, T0 + 1, T0 + 2]
    assert np.all(np.diff(rows["log_time"]) >= 0)
