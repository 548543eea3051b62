"""The seeded trial (issue 15): N simulated patients, each through the whole procedure on its own stack.

Patient i of seed s (bench/trial_patient.py, docs/trial.md) has its own station placement (the holder, the bite
block and the rack a few mm off their drawings in the simulator's world), model error (cable pretension, sheet
bend, sag), head motion (+-5 mm at 0.3 Hz on every axis, drift, a flinch about once a minute; `--head-motion
off`: still), wall stiffness (0.3-3 N/mm, log-uniform), load-cell bias, and sometimes seal failures. Each
patient gets a fresh stack (every service of configs/stack.toml's `sim` backend but the monitor, as processes
over Zenoh on a free loopback port, plain TCP) from a copy of configs/ with the patient's overlay, runs the
procedure once (configs/procedure.toml as it is, or with `--set`), and gives one row (bench/trial_metrics.py):
outcome, each step's time, contact time, the true throat force's share in the window, RMS error about the
setpoint and peak, the bite block's tracking error. Rows go to OUT/trial.csv and OUT/trial.json, the summary
beside the targets and the issue's anchors to stdout, force-over-time plots of the worst runs to OUT/*.png.

  .venv/bin/python bench/trial.py [--patients 50] [--seed 15] [--head-motion on|off] [--out bench/results/trial]
      [--set FILE.toml:TABLE.KEY=VALUE ...] [--plots 3] [--record] [--monitor] [--keep] [--raw]
  .venv/bin/python bench/trial.py --report bench/results/trial/trial.json   (the tables again, nothing run)
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this tree's services (and its services' processes: launch.ROOT is this tree)

from benchutil import free_port  # noqa: E402
from trial_metrics import Window, row  # noqa: E402
from trial_patient import STIFFNESS_N_PER_MM, Patient, config_dir, draw, parse_set  # noqa: E402
from trial_report import (  # noqa: E402
    plot_worst,
    runs_table,
    stiffness_table,
    summary,
    table,
    write_json,
    write_rows,
)

DEFAULT_OUT = ROOT / "bench/results/trial"


# The plotted states: the swab in the mouth, including a fault's stop and the withdrawal after it.
MOUTH = ("sample", "retract", "aborting", "fault", "withdrawing")


def _trace(data: dict[str, Any]) -> dict[str, Any]:
    """The plotted part of a run: from the sample step until the swab is out (the next step, or the run's end)."""
    tr = [(e["t_ns"], e["dest"]) for e in data["events"] if e["kind"] == "transition" and e["dest"]]
    t0 = next((t for t, d in tr if d == "sample"), None)
    if t0 is None:
        return {"t0_ns": 0, "world": [], "force": []}
    t1 = next((t for t, d in tr if t > t0 and d not in MOUTH), 2**63 - 1)
    return {"t0_ns": t0, "world": [(r["t_ns"], r["force_n"], r["contact"]) for r in data["world"]
                                   if t0 <= r["t_ns"] < t1],
            "force": [(t, f) for t, f in data["force"] if t0 <= t < t1],
            "transitions": [(t, d) for t, d in tr if t0 < t < t1]}


def run_trial(patients: list[Patient], out: Path, head_motion: bool = True,
              extra: list[dict[str, dict[str, Any]]] | None = None, plots: int = 3, record: bool = False,
              monitor: bool = False, keep: bool = False, max_time_s: float = 300.0, raw: bool = False
              ) -> dict[str, Any]:
    """Every patient in turn; returns the result written to OUT/trial.json (rows, summary, settings)."""
    from trial_run import run_patient

    os.environ.setdefault("SWAB_INSECURE", "1")  # the trial measures the procedure; bench/tls.py measures TLS
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    traces: dict[str, dict[str, Any]] = {}
    window: Window | None = None
    for p in patients:
        tmp = Path(tempfile.mkdtemp(prefix=f"swab-trial-{p.name}-"))
        cfg = config_dir(ROOT, tmp, p, head_motion, monitor, extra)
        proc = tomllib.loads((cfg / "procedure.toml").read_text())
        window = Window.from_procedure(proc)
        ex = {"monitor": ["--save", str(tmp / "monitor.rrd"), "--no-serve", "--no-spawn"]} if monitor else None
        t = time.monotonic()
        try:
            data = run_patient(cfg, tmp / "logs", f"tcp/127.0.0.1:{free_port()}", p.name, max_time_s, ex,
                               out / f"{p.name}.mcap" if record else None)
        except Exception as exc:  # a stack that did not come up: the row says so, the trial goes on
            data = {"events": [], "states": [], "world": [], "force": [], "tracks": [], "swabs": [],
                    "decode_errors": 0, "ending": f"harness: {exc}", "run_id": "", "wall_s": 0.0, "up_s": 0.0,
                    "exit_codes": {}}
        r = {"patient": p.name, **row(data, window), **{k: v for k, v in p.as_row().items() if k != "name"}}
        r["harness"] = data["ending"] if data["ending"] != "ended" else ""
        r["error"] = r["error"] or r["harness"][:300]
        r["exit_codes_ok"] = all(c == 0 for c in data["exit_codes"].values())
        rows.append(r)
        traces[p.name] = _trace(data)
        if raw:  # everything collected, for a closer look (a few MB a patient)
            with gzip.open(out / f"{p.name}.raw.json.gz", "wt") as f:
                json.dump(data, f)
        print(f"  {p.name}: {r['outcome']} ({r['end_state']}) in {time.monotonic() - t:.0f} s wall, procedure "
              f"{r['procedure_s'] or 0:.1f} s, k {p.stiffness_n_per_mm:.2f} N/mm, peak {r['peak_force_n']:.2f} N"
              + (f", {r['error'][:100]}" if r["outcome"] != "success" else ""), file=sys.stderr, flush=True)
        if keep or r["outcome"] != "success" or not r["exit_codes_ok"]:
            print(f"    configs and logs kept in {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    assert window is not None, "no patients"
    s = summary(rows)
    plotted = [str(x) for x in plot_worst(rows, traces, window, out, plots)] if plots else []
    write_rows(rows, out)
    result = {"settings": {"patients": len(patients), "seed": patients[0].seed if patients else None,
                           "head_motion": head_motion, "extra": extra or [], "window": window.__dict__},
              "summary": s, "rows": rows, "plots": plotted}
    write_json(out / "trial.json", result)
    return result


def _print(res: dict[str, Any]) -> None:
    s = summary(res["rows"])  # from the rows: a trial.json written before a summary field existed prints too
    print(runs_table(res["rows"]))
    print()
    print(table(s, res["settings"]["window"]["limit_n"]))
    print()
    print(stiffness_table(s["by_stiffness"]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--patients", type=int, default=50, help="how many patients (default 50)")
    ap.add_argument("--seed", type=int, default=15, help="the trial's seed (default 15): fixes every patient")
    ap.add_argument("--first", type=int, default=0, help="index of the first patient (rerun one: --first 7 "
                    "--patients 1)")
    ap.add_argument("--head-motion", choices=["on", "off"], default="on")
    ap.add_argument("--stiffness", type=float, nargs=2, default=list(STIFFNESS_N_PER_MM), metavar=("LO", "HI"),
                    help="the wall stiffness range, N/mm, log-uniform (default %(default)s; the stress sweep: 1 3)")
    ap.add_argument("--set", action="append", default=[], metavar="FILE.toml:TABLE.KEY=VALUE",
                    help="a config value for every patient, e.g. procedure.toml:sample.strokes=1 (TOML value)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    ap.add_argument("--plots", type=int, default=3, help="force plots of this many worst runs (0: none)")
    ap.add_argument("--record", action="store_true", help="record each run to OUT/<patient>.mcap")
    ap.add_argument("--monitor", action="store_true", help="run the monitor too (to a .rrd in the temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep every patient's configs and logs")
    ap.add_argument("--raw", action="store_true",
                    help="write what each run left on the bus to OUT/<patient>.raw.json.gz")
    ap.add_argument("--max-time", type=float, default=300.0, help="give up on a run after this many seconds")
    ap.add_argument("--report", type=Path, metavar="TRIAL.json",
                    help="print the tables of a finished trial, run nothing")
    a = ap.parse_args(argv)
    if a.report is not None:
        res = json.loads(a.report.read_text())
        _print(res)
        return 0
    try:
        extra = [parse_set(a.set)] if a.set else []
    except ValueError as exc:
        ap.error(str(exc))
    patients = [draw(a.seed, i, tuple(a.stiffness)) for i in range(a.first, a.first + a.patients)]
    t = time.monotonic()
    res = run_trial(patients, a.out, a.head_motion == "on", extra, a.plots, a.record, a.monitor, a.keep,
                    a.max_time, a.raw)
    _print(res)
    print(f"\n{len(patients)} patients in {time.monotonic() - t:.0f} s; rows in {a.out / 'trial.csv'} and "
          f"{a.out / 'trial.json'}" + (f"; plots {', '.join(res['plots'])}" if res["plots"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
