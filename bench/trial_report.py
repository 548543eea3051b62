"""The trial's outputs: CSV and JSON rows, the summary beside the issue's targets and anchors, the worst runs' plots."""

from __future__ import annotations

import csv
import json
import statistics
from pathlib import Path
from typing import Any

from trial_metrics import THROAT, Window

# (measure, target, the anchors' numbers: issue 15's references)
ANCHORS = {
    "success": ("SR-NOCS: 52 patients; Waterloo: a phantom head a second robot moves at random",),
    "in_window": ("CUHK: 1-D constant-force control (no share published)",),
    "rms": ("Waterloo: compliant insertion reacting to force; CUHK: constant force",),
    "peak": ("SR-NOCS mean peak 5.1 N; Melcher: tolerated 2.4 +- 1.0 N, a swab breaks at ~5 N",),
    "time": ("SR-NOCS: 41.9 s programmed, ~108 s actual",),
}


def write_rows(rows: list[dict[str, Any]], out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols and not isinstance(r[k], dict | list)]
    c, j = out / "trial.csv", out / "trial.json"
    with c.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items() if k in cols})
    return c, j


def _f(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    ok = [r for r in rows if r["outcome"] == "success"]
    outcomes: dict[str, int] = {}
    for r in rows:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    contact = [r for r in rows if r["in_window_pct"] is not None]
    tot = sum(r["contact_s"] for r in contact)
    pooled = sum(r["contact_s"] * r["in_window_pct"] for r in contact) / tot if tot > 0 else None
    rms = [r["rms_error_n"] for r in contact]
    times = [r["procedure_s"] for r in ok if r["procedure_s"] is not None]
    track = [r["track_p95_mm"] for r in rows if r["track_p95_mm"] is not None]
    return {
        "patients": n, "success": len(ok), "success_pct": 100.0 * len(ok) / n if n else None,
        "outcomes": outcomes, "over_force": outcomes.get("over_force", 0),
        "in_window_pooled_pct": pooled, "in_window_min_pct": min((r["in_window_pct"] for r in contact), default=None),
        "rms_median_n": statistics.median(rms) if rms else None, "rms_max_n": max(rms, default=None),
        "peak_max_n": max((r["peak_force_n"] for r in rows), default=None),
        "time_median_s": statistics.median(times) if times else None, "time_max_s": max(times, default=None),
        "track_p95_median_mm": statistics.median(track) if track else None,
        "patient_wall_median_s": statistics.median(r["wall_s"] + r["stack_up_s"] for r in rows) if rows else None,
        "by_stiffness": by_stiffness(rows),
    }


def table(s: dict[str, Any], limit_n: float) -> str:
    """Markdown: each target, this trial's number, met or not, the anchors."""
    def met(ok: bool | None) -> str:
        return "-" if ok is None else ("met" if ok else "**missed**")
    sp, iw, rm, pk, tm = (s["success_pct"], s["in_window_pooled_pct"], s["rms_max_n"], s["peak_max_n"],
                          s["time_median_s"])
    lines = [
        "| measure | target | this trial | | anchors |", "|---|---|---|---|---|",
        f"| success over {s['patients']} seeded patients | >= 98 %, failures safe aborts | {_f(sp, '.1f')} % "
        f"({s['success']}/{s['patients']}; {', '.join(f'{k} {v}' for k, v in sorted(s['outcomes'].items()))}) | "
        f"{met(None if sp is None else sp >= 98.0 and s['over_force'] == 0)} | {ANCHORS['success'][0]} |",
        f"| contact time in 0.3-1.5 N | >= 95 % | {_f(iw, '.1f')} % pooled, worst run "
        f"{_f(s['in_window_min_pct'], '.1f')} % | {met(None if iw is None else iw >= 95.0)} | "
        f"{ANCHORS['in_window'][0]} |",
        f"| RMS force error about the setpoint, in contact | <= 0.2 N | median {_f(s['rms_median_n'], '.3f')} N, "
        f"worst {_f(rm, '.3f')} N | {met(None if rm is None else rm <= 0.2)} | {ANCHORS['rms'][0]} |",
        f"| peak force, any run | < 2.0 N, limit {limit_n:g} N never crossed | {_f(pk, '.2f')} N | "
        f"{met(None if pk is None else pk < 2.0)} | {ANCHORS['peak'][0]} |",
        f"| median procedure time (successful runs) | <= 45 s | {_f(tm, '.1f')} s (max {_f(s['time_max_s'], '.1f')} s)"
        f" | {met(None if tm is None else tm <= 45.0)} | {ANCHORS['time'][0]} |",
        f"| bite-block tracking error while sampling (p95, median run) | (feed-forward) | "
        f"{_f(s['track_p95_median_mm'])} mm | | |",
    ]
    return "\n".join(lines)


def runs_table(rows: list[dict[str, Any]]) -> str:
    head = ("patient", "outcome", "k N/mm", "seal fails", "time s", "contact s", "in window %", "RMS N", "peak N",
            "peak in", "track p95 mm")
    out = [" ".join(f"{h:>12}" for h in head)]
    for r in rows:
        vals = (r["patient"], r["outcome"], _f(r["stiffness_n_per_mm"]), str(r["seal_failures"]),
                _f(r["procedure_s"], ".1f"), _f(r["contact_s"], ".1f"), _f(r["in_window_pct"], ".1f"),
                _f(r["rms_error_n"], ".3f"), _f(r["peak_force_n"]), r.get("peak_in") or "-", _f(r["track_p95_mm"]))
        out.append(" ".join(f"{v:>12}" for v in vals))
    return "\n".join(out)


STIFFNESS_BINS = ((0.1, 0.3), (0.3, 1.0), (1.0, 3.0))  # N/mm: soft, the trial's stiff end, the stress sweep


def by_stiffness(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Success, in-window share (pooled), worst RMS and peak per wall-stiffness bin: where the regulation holds."""
    out = []
    for lo, hi in STIFFNESS_BINS:
        rs = [r for r in rows if lo <= r["stiffness_n_per_mm"] < hi or (hi == STIFFNESS_BINS[-1][1]
                                                                         and r["stiffness_n_per_mm"] == hi)]
        c = [r for r in rs if r["in_window_pct"] is not None]
        tot = sum(r["contact_s"] for r in c)
        out.append({"k_n_per_mm": [lo, hi], "patients": len(rs), "success": sum(r["outcome"] == "success" for r in rs),
                    "in_window_pooled_pct": sum(r["contact_s"] * r["in_window_pct"] for r in c) / tot if tot else None,
                    "rms_max_n": max((r["rms_error_n"] for r in c), default=None),
                    "peak_max_n": max((r["peak_force_n"] for r in rs), default=None)})
    return out


def stiffness_table(bins: list[dict[str, Any]]) -> str:
    lines = ["| wall k (N/mm) | patients | success | in window (pooled) | worst RMS | highest peak |",
             "|---|---|---|---|---|---|"]
    for b in bins:
        lo, hi = b["k_n_per_mm"]
        lines.append(f"| {lo:g}-{hi:g} | {b['patients']} | {b['success']} | {_f(b['in_window_pooled_pct'], '.1f')} % | "
                     f"{_f(b['rms_max_n'], '.3f')} N | {_f(b['peak_max_n'])} N |")
    return "\n".join(lines)


def badness(r: dict[str, Any]) -> tuple[int, float, float]:
    """Worst first: not a success, then the highest peak, then the least time in the window."""
    return (r["outcome"] == "success", -r["peak_force_n"], r["in_window_pct"] if r["in_window_pct"] is not None
            else -1.0)


def plot_worst(rows: list[dict[str, Any]], traces: dict[str, dict[str, Any]], w: Window, out: Path, k: int
               ) -> list[Path]:
    """Force over time (the true throat force and the tool head's reading) from the sample step until the swab is
    out of the mouth, for the `k` worst runs; one PNG each, the run's transitions marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for r in sorted(rows, key=badness)[:k]:
        tr = traces.get(r["patient"])
        if not tr or not tr["world"]:
            continue
        t0 = tr["t0_ns"]
        fig, ax = plt.subplots(figsize=(9, 3.6))
        ax.axhspan(w.force_min_n, w.force_max_n, color="tab:green", alpha=0.12, label="window")
        ax.axhline(w.setpoint_n, color="tab:green", lw=0.8, ls="--", label="setpoint")
        ax.axhline(w.limit_n, color="tab:red", lw=0.8, label="limit")
        ax.plot([(t - t0) * 1e-9 for t, _, _ in tr["world"]], [f if c == THROAT else 0.0 for _, f, c in tr["world"]],
                lw=1.2, label="true throat force")
        if tr["force"]:
            ax.plot([(t - t0) * 1e-9 for t, _ in tr["force"]], [f for _, f in tr["force"]], lw=0.6, alpha=0.7,
                    label="tool head reading")
        for t, d in tr.get("transitions", []):
            ax.axvline((t - t0) * 1e-9, color="grey", lw=0.6, ls=":")
            ax.annotate(d, ((t - t0) * 1e-9, 1.0), xycoords=("data", "axes fraction"), fontsize=7, rotation=90,
                        va="top", ha="right", color="grey", annotation_clip=True)
        touch = [(t - t0) * 1e-9 for t, f, c in tr["world"] if c == THROAT and f > 0.0]
        if touch:  # the contact and a little around it (a run's seek, dwell and withdrawal take ~30 s)
            ax.set_xlim(max(0.0, touch[0] - 1.5), touch[-1] + 1.5)
        ax.set_xlabel("s from the start of the sample step")
        ax.set_ylabel("N")
        ax.set_title(f"{r['patient']}: {r['outcome']}, k {r['stiffness_n_per_mm']:.2f} N/mm, peak "
                     f"{r['peak_force_n']:.2f} N, in window {_f(r['in_window_pct'], '.0f')} %", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        p = out / f"trial_{r['patient']}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def write_json(path: Path, result: dict[str, Any]) -> None:
    path.write_text(json.dumps(result, indent=1, default=str))
