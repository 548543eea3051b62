"""bench/trial.py, the short version: two seeded patients through the whole procedure, each on its own stack."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from .conftest import ROOT
from .stack_util import FAST

sys.path.insert(0, str(ROOT / "bench"))
from trial_metrics import Window, force_stats, outcome, peak_in
from trial_patient import STIFFNESS_N_PER_MM, draw

W = Window(force_min_n=0.3, force_max_n=1.5, limit_n=2.0, setpoint_n=0.8)


def _sets(over: dict[str, dict[str, Any]], prefix: str = "") -> list[str]:
    """tests/stack_util.FAST as the trial's `--set FILE.toml:TABLE.KEY=VALUE` arguments."""
    out: list[str] = []
    for f, table in over.items():
        def walk(node: dict[str, Any], path: str, f: str = f) -> None:
            for k, v in node.items():
                if isinstance(v, dict):
                    walk(v, f"{path}{k}.")
                else:
                    out.append(f"{f}:{path}{k}={json.dumps(v)}")
        walk(table, prefix)
    return out


def test_patients_are_drawn_from_the_seed_alone():
    assert draw(15, 3) == draw(15, 3)
    assert draw(15, 3) != draw(15, 4) and draw(15, 3) != draw(16, 3)
    ks = [draw(15, i).stiffness_n_per_mm for i in range(200)]
    assert STIFFNESS_N_PER_MM[0] <= min(ks) and max(ks) <= STIFFNESS_N_PER_MM[1]
    assert {draw(15, i).seal_failures for i in range(200)} == {0, 1, 2}


def test_force_statistics_and_outcomes():
    # 50 Hz truth: 1 s clear, 2 s at 0.8 N, 0.5 s at 1.6 N (out of the window), clear again.
    f = [0.0] * 50 + [0.8] * 100 + [1.6] * 25 + [0.0] * 25
    world = [{"t_ns": i * 20_000_000, "force_n": x, "contact": "throat" if x else None} for i, x in enumerate(f)]
    s = force_stats(world, (0, 2**62), W)
    assert s["contact_s"] == pytest.approx(2.5)
    assert s["in_window_pct"] == pytest.approx(80.0)
    assert s["rms_error_n"] == pytest.approx((0.8**2 * 0.5 / 2.5) ** 0.5)
    tr = [(0, "sample", ""), (2_900_000_000, "fault", "over-force")]  # the 1.6 N part comes after the fault
    assert peak_in(world, tr) == "fault" and peak_in(world[:100], tr) == "sample"
    swab = {"sampled": True, "tube": "t1"}
    assert outcome("done", "ended", 1.6, W, swab, False) == "success"
    assert outcome("done", "ended", 2.0, W, swab, False) == "over_force"
    assert outcome("done", "ended", 1.0, W, {"sampled": False, "tube": "t1"}, False) == "done_unsampled"
    assert outcome("idle", "ended", 1.0, W, None, False) == "safe_abort"
    assert outcome("fault", "ended", 1.0, W, None, True) == "unsafe_end"


@pytest.mark.integration
def test_two_seeded_patients_through_the_whole_procedure(tmp_path: Path):
    """Patients 2 and 3 of seed 15 (walls 0.40 and 0.56 N/mm; patient 3's first grasp fails to seal), still heads,
    the integration tests' faster procedure with the force-regulated sampling (the trial's): both sampled and in
    a tube, rows and plots written. Moving heads are the benchmark's (docs/trial.md: 82 % of them succeed
    today, so two of them would not make a test that passes every time)."""
    assert draw(15, 3).seal_failures == 1
    out = tmp_path / "trial"
    cmd = [sys.executable, str(ROOT / "bench/trial.py"), "--seed", "15", "--first", "2", "--patients", "2",
           "--head-motion", "off", "--plots", "1", "--out", str(out), "--max-time", "150",
           "--set", "procedure.toml:sample.mode=regulated",
           # The loop's staleness relaxed as the stack's deadmen are for a loaded machine (tests/stack_util.FAST).
           "--set", "procedure.toml:sample.force_control.max_age_s=0.5"]
    for s in _sets(FAST):
        cmd += ["--set", s]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=280)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = list(csv.DictReader((out / "trial.csv").open()))
    assert [r["patient"] for r in rows] == ["s15-p02", "s15-p03"]
    data = json.loads((out / "trial.json").read_text())
    for r in data["rows"]:
        assert r["outcome"] == "success", (r["patient"], r["error"], res.stderr[-2000:])
        assert r["exit_codes_ok"] and r["decode_errors"] == 0
        assert r["peak_force_n"] < W.limit_n and r["contact_s"] > 0.5 and r["in_window_pct"] is not None
        assert all(r[f"t_{s}_s"] > 0 for s in ("pick_swab", "go_to_patient", "sample", "into_tube", "home"))
        assert r["tracks"] > 10 and r["track_p95_mm"] < 5.0  # tracked while sampling (the bite block in view)
    assert data["rows"][1]["seal_failures"] == 1
    assert data["summary"]["success"] == 2 and data["summary"]["over_force"] == 0
    assert len(data["plots"]) == 1 and Path(data["plots"][0]).stat().st_size > 10_000
    assert "| success over 2 seeded patients |" in res.stdout and "| 0.3-1 | 2 | 2 |" in res.stdout
    again = subprocess.run([sys.executable, str(ROOT / "bench/trial.py"), "--report", str(out / "trial.json")],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "| success over 2 seeded patients |" in again.stdout, again.stderr
