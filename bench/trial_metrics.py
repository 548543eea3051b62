"""One trial run's row from what it left on the bus: outcome, step times, force statistics, tracking error."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

STEPS = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release", "home"]
MAX_DT_S = 0.1  # a truth sample's weight is the time to the next one, at most this (a gap is not contact time)
THROAT = "throat"  # the simulator's name of the pharyngeal wall's contact (services/sim/contacts.py)


@dataclass(frozen=True)
class Window:
    """The procedure's force numbers ([sample] and [sample.force_control] of the run's procedure.toml)."""

    force_min_n: float
    force_max_n: float
    limit_n: float
    setpoint_n: float

    @classmethod
    def from_procedure(cls, proc: dict[str, Any]) -> Window:
        s = proc["sample"]
        return cls(s["force_min_n"], s["force_max_n"], s["force_limit_n"],
                   s.get("force_control", {}).get("setpoint_n", (s["force_min_n"] + s["force_max_n"]) / 2))


def transitions(data: dict[str, Any]) -> list[tuple[int, str, str]]:
    return [(e["t_ns"], e["dest"], e["reason"]) for e in data["events"] if e["kind"] == "transition" and e["dest"]]


def step_times(tr: list[tuple[int, str, str]]) -> dict[str, float]:
    """Each step's duration (s) on the runner's message clock; a step entered twice adds up."""
    out: dict[str, float] = {}
    for (a, name, _), (b, _, _) in itertools.pairwise(tr):
        if name in STEPS:
            out[name] = out.get(name, 0.0) + (b - a) * 1e-9
    return out


def interval(tr: list[tuple[int, str, str]], names: set[str]) -> tuple[int, int] | None:
    """From the first entry into any of `names` to the first transition into a state outside them after it."""
    start = next((i for i, (_, d, _) in enumerate(tr) if d in names), None)
    if start is None:
        return None
    end = next((t for t, d, _ in tr[start + 1:] if d not in names), None)
    return tr[start][0], end if end is not None else 2**63 - 1


def _weights(t_ns: np.ndarray) -> np.ndarray:
    if len(t_ns) == 0:
        return t_ns.astype(float)
    dt = np.diff(t_ns, append=t_ns[-1]) * 1e-9
    dt[-1] = np.median(dt[:-1]) if len(dt) > 1 else 0.02
    return np.minimum(dt, MAX_DT_S)


def force_stats(world: list[dict[str, Any]], span: tuple[int, int] | None, w: Window) -> dict[str, Any]:
    """Contact: from the first to the last true throat force at or above the window's floor inside `span` (the
    sample step); the in-window share (time-weighted) and the RMS error about the setpoint over it."""
    out: dict[str, Any] = {"contact_s": 0.0, "in_window_pct": None, "rms_error_n": None, "mean_force_n": None}
    if span is None:
        return out
    rows = [r for r in world if span[0] <= r["t_ns"] < span[1]]
    t = np.array([r["t_ns"] for r in rows], dtype=np.int64)
    f = np.array([r["force_n"] if r["contact"] == THROAT else 0.0 for r in rows])
    on = np.flatnonzero(f >= w.force_min_n)
    if len(on) == 0:
        return out
    i0, i1 = on[0], on[-1] + 1
    tt, ff = t[i0:i1], f[i0:i1]
    wt = _weights(tt)
    tot = float(wt.sum())
    if tot <= 0:
        return out
    inside = (ff >= w.force_min_n) & (ff <= w.force_max_n)
    out.update(contact_s=tot, in_window_pct=100.0 * float(wt[inside].sum()) / tot,
               rms_error_n=float(np.sqrt(np.sum(wt * (ff - w.setpoint_n) ** 2) / tot)),
               mean_force_n=float(np.sum(wt * ff) / tot))
    return out


def peak_throat(world: list[dict[str, Any]]) -> float:
    return max((r["force_n"] for r in world if r["contact"] == THROAT), default=0.0)


def state_at(tr: list[tuple[int, str, str]], t_ns: int) -> str | None:
    """The runner's state at `t_ns`: the destination of the last transition before it."""
    return next((d for t, d, _ in reversed(tr) if t <= t_ns), None)


def peak_in(world: list[dict[str, Any]], tr: list[tuple[int, str, str]]) -> str | None:
    """Where the run's peak throat force happened (e.g. `sample`, or `fault` after the stop)."""
    rows = [r for r in world if r["contact"] == THROAT]
    if not rows:
        return None
    return state_at(tr, max(rows, key=lambda r: r["force_n"])["t_ns"])


def tracking_error(world: list[dict[str, Any]], tracks: list[dict[str, Any]], span: tuple[int, int] | None
                   ) -> dict[str, Any]:
    """The bite block's track (state `tracking`) against the true marker in the robot base frame at the track's
    stamp (linear between world states): 3-D error, raw and with its mean (the model error's constant offset)
    removed."""
    out: dict[str, Any] = {"tracks": 0, "track_mean_mm": None, "track_p95_mm": None, "track_max_mm": None,
                           "track_debiased_p95_mm": None, "track_lost": 0}
    if span is None:
        return out
    truth = [(r["t_ns"], (np.linalg.inv(np.reshape(r["base"], (4, 4))) @ np.reshape(r["marker"], (4, 4)))[:3, 3])
             for r in world if r["marker"] is not None]
    if len(truth) < 2:
        return out
    ts = np.array([s for s, _ in truth], dtype=np.int64)
    ps = np.array([p for _, p in truth])
    mine = [k for k in tracks if k["object"] == "patient" and span[0] <= k["t_ns"] < span[1]]
    out["track_lost"] = sum(1 for k in mine if k["state"] == "lost")
    errs = []
    for k in mine:
        if k["state"] != "tracking":
            continue
        i = int(np.searchsorted(ts, k["t_ns"]))
        if i == 0 or i >= len(ts):
            continue
        a = (k["t_ns"] - ts[i - 1]) / (ts[i] - ts[i - 1])
        errs.append(np.reshape(k["pose"], (4, 4))[:3, 3] - (ps[i - 1] + a * (ps[i] - ps[i - 1])))
    if not errs:
        return out
    e = np.array(errs)
    n = np.linalg.norm(e, axis=1)
    d = np.linalg.norm(e - e.mean(axis=0), axis=1)
    out.update(tracks=len(errs), track_mean_mm=float(n.mean()), track_p95_mm=float(np.percentile(n, 95)),
               track_max_mm=float(n.max()), track_debiased_p95_mm=float(np.percentile(d, 95)))
    return out


def outcome(end: str | None, ending: str, peak_n: float, w: Window, swab: dict[str, Any] | None,
            in_mouth: bool) -> str:
    """success: done, and the simulator says the swab sampled the wall and its head is in a tube.
    over_force: the true throat force reached the limit, whatever the end. safe_abort: ended without the swab
    in the mouth and below the limit. Else what went wrong."""
    if peak_n >= w.limit_n:
        return "over_force"
    if ending != "ended":
        return "timeout" if ending == "timeout" else "harness"
    if end == "done":
        if swab is not None and swab["sampled"] and swab["tube"]:
            return "success"
        return "done_unsampled"
    return "unsafe_end" if in_mouth else "safe_abort"


def row(data: dict[str, Any], w: Window) -> dict[str, Any]:
    tr = transitions(data)
    steps = step_times(tr)
    end = tr[-1][1] if tr else None
    t0 = next((t for t, d, _ in tr if d == "preflight"), None)
    total = (tr[-1][0] - t0) * 1e-9 if tr and t0 is not None else None
    sample = interval(tr, {"sample"})
    mouth = interval(tr, {"sample", "retract"})
    world = data["world"]
    peak = peak_throat(world)
    # The swab the run took: the one held or sampled last (its truth carries the simulator's own verdict).
    swab = next((s for s in data["swabs"] if s["sampled"]), None) or \
        next((s for s in data["swabs"] if s["status"] != "in_holder"), None)
    in_mouth = data["states"][-1]["swab_in_mouth"] if data["states"] else False
    errors = [s["last_error"] for s in data["states"] if s["last_error"]]
    meas = [f for t, f in data["force"] if mouth and mouth[0] <= t < mouth[1]]
    r: dict[str, Any] = {
        "outcome": outcome(end, data["ending"], peak, w, swab, in_mouth), "end_state": end,
        "error": errors[-1] if errors else (tr[-1][2] if tr and end != "done" else ""),
        "procedure_s": total, "stack_up_s": data["up_s"], "wall_s": data["wall_s"],
        "peak_force_n": peak, "peak_in": peak_in(world, tr), "peak_measured_n": max(meas, default=None),
        "sim_contact_s": swab["contact_s"] if swab else None, "sim_sampled": bool(swab and swab["sampled"]),
        "swab_status": swab["status"] if swab else None, "tube": swab["tube"] if swab else None,
        "decode_errors": data["decode_errors"],
    }
    r.update(force_stats(world, sample, w))
    r.update(tracking_error(world, data["tracks"], mouth))
    for s in STEPS:
        r[f"t_{s}_s"] = steps.get(s)
    return r
