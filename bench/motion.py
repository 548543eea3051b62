"""Motion benchmark: the old hand-written planners (commit 0548b8f, loaded from git) against Ruckig, same run.

For a seeded set of joint moves, Cartesian lines, the motors' synchronised moves and stop ramps, and
procedure-like multi-waypoint sequences: duration, peak cable speed / acceleration / jerk (finite differences
of the plan resampled at 500 Hz) and planning time; for the sequences stop-and-go against blended.
`python bench/motion.py [--quick]` prints a table and writes bench/results/motion.json.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import platform
import statistics
import subprocess
import sys
import time
import types
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.motors import profile as new_mprof  # noqa: E402
from services.robot_model import model as m  # noqa: E402
from services.robot_model import plan as new_plan  # noqa: E402
from services.robot_model.robot import DEFAULT_CONFIG, load_model  # noqa: E402

BASELINE = "0548b8f"
PLAN_HZ, DENSE_HZ = 50.0, 500.0
# The procedure's joint limits (configs/procedure.toml) and the Cartesian defaults of PlanRequest.
JOINT = {"max_speed": 0.6, "max_accel": 1.5}
CART = {"max_speed": 20.0, "max_accel": 50.0}
CABLES = new_plan.CableLimits(np.full(8, 40.0), np.full(8, 400.0), np.full(8, 20_000.0))  # configs/motors.toml
MM_PER_STEP = 2 * math.pi * 10 / 3200


def load_old(path: str, name: str, replace: dict[str, str]) -> types.ModuleType:
    """A module of the baseline commit, from git, under its own name (never copied into services/)."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASELINE}:{path}"], check=True, capture_output=True,
                         text=True).stdout
    for a, b in replace.items():
        src = src.replace(a, b)
    mod = types.ModuleType(name)
    mod.__file__ = f"{BASELINE}:{path}"
    sys.modules[name] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


OLD_PROFILE = load_old("services/robot_model/profile.py", "old_profile", {})
OLD_PLAN = load_old("services/robot_model/plan.py", "old_plan",
                    {"from services.robot_model.profile import": "from old_profile import"})
OLD_MPROF = load_old("services/motors/profile.py", "old_motor_profile",
                     {"from services.robot_model.profile import": "from old_profile import"})


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def cable_peaks(cables: np.ndarray, hz: float) -> tuple[float, float, float]:
    h = 1.0 / hz
    d = [np.abs(np.diff(cables, k, axis=0)).max() / h**k if len(cables) > k else 0.0 for k in (1, 2, 3)]
    return float(d[0]), float(d[1]), float(d[2])


def summary(items: list[dict[str, float]]) -> dict[str, float]:
    keys = items[0].keys()
    out = {f"{k}_median": statistics.median(it[k] for it in items) for k in keys}
    out.update({f"{k}_max": max(it[k] for it in items) for k in keys})
    out.update({f"{k}_total": sum(it[k] for it in items) for k in ("duration_s", "plan_ms") if k in keys})
    return out


def measure(planner: Callable[..., Any], *args: Any, **kw: Any) -> dict[str, float]:
    """One plan at the procedure's rate (duration, planning time) and the same at 500 Hz (cable peaks)."""
    dt, p = timed(partial(planner, *args, rate_hz=PLAN_HZ, **kw))
    dense = planner(*args, rate_hz=DENSE_HZ, **kw)
    v, a, j = cable_peaks(dense.cable_mm, DENSE_HZ)
    return {"duration_s": float(p.duration_s), "plan_ms": dt * 1e3, "cable_v_mm_s": v, "cable_a_mm_s2": a,
            "cable_j_mm_s3": j}


def joint_moves(model: Any, rng: np.random.Generator, n: int) -> dict[str, Any]:
    lim = np.radians(60.0)
    old, new = [], []
    for _ in range(n):
        a0, a1 = rng.uniform(-lim, lim, 4), rng.uniform(-lim, lim, 4)
        old.append(measure(OLD_PLAN.plan_joint, model, a0, a1, **JOINT))
        new.append(measure(new_plan.plan_joint, model, a0, a1, cable_limits=CABLES, **JOINT))
    return {"old": summary(old), "ruckig": summary(new)}


def cartesian_moves(model: Any, rng: np.random.Generator, n: int) -> dict[str, Any]:
    old, new = [], []
    while len(new) < n:
        a0 = rng.uniform(-0.6, 0.6, 4)
        a1 = np.clip(a0 + rng.uniform(-0.15, 0.15, 4), -0.7, 0.7)
        goal = m.tool_pose(model, a1)[:3, 3]
        try:
            o = measure(OLD_PLAN.plan_cartesian, model, a0, goal, **CART)
            r = measure(new_plan.plan_cartesian, model, a0, goal, cable_limits=CABLES, **CART)
        except (OLD_PLAN.PlanError, new_plan.PlanError):
            continue  # a line that leaves the workspace: both refuse it, not a timing sample
        old.append(o)
        new.append(r)
    return {"old": summary(old), "ruckig": summary(new)}


def sequences(model: Any, rng: np.random.Generator, n: int) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Procedure-like waypoint sequences: survey sweeps (monotone in most joints) and break-off rocking."""
    out: dict[str, list[dict[str, float]]] = {"old_stop_and_go": [], "ruckig_stop_and_go": [], "ruckig_blended": []}
    for k in range(n):
        base = rng.uniform(-0.5, 0.5, 4)
        if k % 2 == 0:  # sweep: 4-6 poses along a direction, with a little wander
            step = rng.uniform(-0.12, 0.12, 4)
            pts = [base + i * step + rng.uniform(-0.02, 0.02, 4) for i in range(rng.integers(4, 7))]
        else:  # break-off: rock one section around a pose while another keeps bending
            pts = [base + np.array([0.0, 0.0, 0.08 * (-1) ** i, 0.05 * i]) for i in range(5)]
        pts = [np.clip(p, -1.2, 1.2) for p in pts]
        t_old = plan_old = 0.0
        for a, b in itertools.pairwise(pts):
            dt, p = timed(partial(OLD_PLAN.plan_joint, model, a, b, rate_hz=PLAN_HZ, **JOINT))
            t_old += p.duration_s
            plan_old += dt * 1e3
        out["old_stop_and_go"].append({"duration_s": t_old, "plan_ms": plan_old})
        for key, blend in (("ruckig_stop_and_go", False), ("ruckig_blended", True)):
            dt, p = timed(partial(new_plan.plan_joint, model, pts[0], pts[-1], via=pts[1:-1], blend_via=blend,
                                  rate_hz=PLAN_HZ, cable_limits=CABLES, **JOINT))
            out[key].append({"duration_s": p.duration_s, "plan_ms": dt * 1e3})
    return {k: summary(v) for k, v in out.items()}, []


def motor_moves(model: Any, rng: np.random.Generator, n: int) -> dict[str, Any]:
    vmax, amax, jmax = (np.full(8, x / MM_PER_STEP) for x in (40.0, 400.0, 20_000.0))
    home = m.cable_lengths(model, np.zeros(4))
    res: dict[str, list[dict[str, float]]] = {"old_trapezoid": [], "ruckig_trapezoid": [], "ruckig_jerk_limited": []}
    stops: dict[str, list[float]] = {"old": [], "ruckig": []}
    for _ in range(n):
        x0 = np.round((m.cable_lengths(model, rng.uniform(-1.2, 1.2, 4)) - home) / MM_PER_STEP)
        x1 = np.round((m.cable_lengths(model, rng.uniform(-1.2, 1.2, 4)) - home) / MM_PER_STEP)
        for key, fn in (("old_trapezoid", partial(OLD_MPROF.plan_sync, x0, x1, vmax, amax)),
                        ("ruckig_trapezoid", partial(new_mprof.plan_sync, x0, x1, vmax, amax)),
                        ("ruckig_jerk_limited", partial(new_mprof.plan_sync, x0, x1, vmax, amax, jmax, True))):
            dt, p = timed(fn)
            res[key].append({"duration_s": p.T, "plan_ms": dt * 1e3})
        # A stop from the middle of the move: the same velocities for both ramps.
        p = new_mprof.plan_sync(x0, x1, vmax, amax, jmax, True)
        _x, v, a = p.sample(p.T / 2)
        stops["old"].append(OLD_MPROF.Decel.plan(x0, v, amax).T)
        stops["ruckig"].append(new_mprof.Decel.plan(x0, v, amax, jmax, a).T)
    out: dict[str, Any] = {k: summary(v) for k, v in res.items()}
    out["stop_from_mid_move_s"] = {k: {"median": statistics.median(v), "max": max(v)} for k, v in stops.items()}
    full = 40.0 / MM_PER_STEP
    out["stop_from_40_mm_s"] = {"old": OLD_MPROF.Decel.plan(np.zeros(1), [full], amax[:1]).T,
                                "ruckig": new_mprof.Decel.plan(np.zeros(1), [full], amax[:1], jmax[:1]).T}
    return out


def table(res: dict[str, Any]) -> str:
    lines = [f"{'case':<34}{'duration s':>12}{'plan ms':>10}{'cable v':>10}{'cable a':>10}{'cable j':>11}",
             "-" * 87]
    for case in ("joint", "cartesian"):
        for who in ("old", "ruckig"):
            s = res[case][who]
            lines.append(f"{case + ' ' + who + ' (median)':<34}{s['duration_s_median']:>12.3f}"
                         f"{s['plan_ms_median']:>10.2f}{s['cable_v_mm_s_max']:>10.1f}{s['cable_a_mm_s2_max']:>10.1f}"
                         f"{s['cable_j_mm_s3_max']:>11.0f}")
    lines.append("  (cable peaks: the worst over the set, limits 40 mm/s, 400 mm/s^2, 20000 mm/s^3)")
    for who, s in res["sequences"].items():
        lines.append(f"{'sequences ' + who + ' (total)':<34}{s['duration_s_total']:>12.2f}{s['plan_ms_median']:>10.2f}")
    for who, s in res["motors"].items():
        if who.startswith("stop"):
            continue
        lines.append(f"{'motor move ' + who + ' (median)':<34}{s['duration_s_median']:>12.3f}"
                     f"{s['plan_ms_median']:>10.3f}")
    st = res["motors"]["stop_from_mid_move_s"]
    lines.append(f"{'stop ramp mid-move old / ruckig':<34}{st['old']['median']:>7.3f} / {st['ruckig']['median']:.3f} s"
                 f" (median); from 40 mm/s {res['motors']['stop_from_40_mm_s']['old']:.3f} / "
                 f"{res['motors']['stop_from_40_mm_s']['ruckig']:.3f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "motion.json"))
    ap.add_argument("--quick", action="store_true", help="a short run (fewer moves)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    n_joint, n_cart, n_seq, n_motor = (20, 4, 6, 40) if args.quick else (200, 30, 40, 400)
    model = load_model(DEFAULT_CONFIG)
    rng = np.random.default_rng(args.seed)
    res: dict[str, Any] = {
        "baseline": BASELINE, "quick": args.quick, "seed": args.seed, "plan_hz": PLAN_HZ, "dense_hz": DENSE_HZ,
        "joint_limits": JOINT, "cartesian_limits": CART, "host": platform.node(),
        "joint": joint_moves(model, rng, n_joint),
        "cartesian": cartesian_moves(model, rng, n_cart),
        "sequences": sequences(model, rng, n_seq)[0],
        "motors": motor_moves(model, rng, n_motor),
    }
    print(table(res))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
