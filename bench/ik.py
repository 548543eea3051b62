"""IK benchmark: solve_ik/track_ik against the old solver (0548b8f) and plain scipy least_squares, same targets."""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares, minimize

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.robot_model import fastkin, ik, iksolve, seed  # noqa: E402
from services.robot_model import model as m  # noqa: E402
from services.robot_model.robot import DEFAULT_CONFIG, RobotModel, load_model  # noqa: E402

BASELINE = "0548b8f"
POS_TOL_MM = 0.01


def old_ik() -> types.ModuleType:
    """The solver before issue 14, from git (never copied into services/)."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASELINE}:services/robot_model/ik.py"],
                         capture_output=True, text=True, check=True).stdout  # fmt: skip
    mod = types.ModuleType("old_ik_0548b8f")
    sys.modules[mod.__name__] = mod  # dataclasses look their module up
    exec(compile(src, f"{BASELINE}:services/robot_model/ik.py", "exec"), mod.__dict__)
    return mod


def scipy_plain(model: RobotModel, t: np.ndarray) -> tuple[np.ndarray, float]:
    """Plain bounded least_squares on the same FK from the zero configuration (scipy's defaults)."""
    sol = least_squares(lambda a: m.tool_pose(model, a)[:3, 3] - t, np.zeros(4), bounds=(-model.limit, model.limit))
    a = np.asarray(sol.x)
    return a, float(np.linalg.norm(m.tool_pose(model, a)[:3, 3] - t))


def unreachable_targets(model: RobotModel, n: int, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """A third beyond the path-length ball, the rest 0.5-20 mm beyond the workspace's support plane.

    The support plane in direction d is max over configurations of p.d, found by L-BFGS-B from the 20
    best grid samples (independent of the solver under test); a point beyond it is unreachable.
    """
    tab = seed.table(model, False)
    out, kinds = [], []
    for k in range(n):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        if k % 3 == 0:
            out.append(d * (tab.reach_mm + rng.uniform(5.0, 200.0)))
            kinds.append("beyond the reach ball")
            continue
        best = -math.inf
        bounds = list(zip(-model.limit, model.limit, strict=True))
        for i in np.argsort(tab.points @ d)[-20:]:
            r = minimize(lambda a, d=d: -(m.tool_pose(model, a)[:3, 3] @ d), tab.alpha[i], method="L-BFGS-B",
                         bounds=bounds, options={"ftol": 1e-14, "gtol": 1e-10})  # fmt: skip
            best = max(best, -float(r.fun))
        p = tab.points[int(np.argmax(tab.points @ d))]
        # Project the best sample onto the support plane, then step out along d.
        out.append(p + d * (best - p @ d + rng.uniform(0.5, 20.0)))
        kinds.append("0.5-20 mm outside")
    return np.array(out), kinds


def timeit_us(fn: Callable[[], Any], number: int = 2000) -> float:
    t0 = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - t0) / number * 1e6


def stats(name: str, times_s: list[float], ok: list[bool], err_mm: list[float], **extra: Any) -> dict[str, Any]:
    t = np.array(times_s) * 1e3
    return {"name": name, "n": len(t), "median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
            "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max()), "success_pct": 100.0 * sum(ok) / len(ok),
            "max_pos_err_mm": float(max(err_mm)), **extra}  # fmt: skip


def run(name: str, items: list[Any], fn: Callable[[Any], tuple[bool, float]], **extra: Any) -> dict[str, Any]:
    times, oks, errs = [], [], []
    for it in items:
        t0 = time.perf_counter()
        ok, err = fn(it)
        times.append(time.perf_counter() - t0)
        oks.append(ok)
        errs.append(err)
    return stats(name, times, oks, errs, **extra)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "ik.json"))
    ap.add_argument("--quick", action="store_true", help="short run (fewer targets)")
    ap.add_argument("--n", type=int, default=None, help="reachable targets for the new solver (default 2000)")
    ap.add_argument("--n-base", type=int, default=None, help="targets for the old solver and scipy (default 200)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    n = args.n or (200 if args.quick else 2000)
    nb = args.n_base or (30 if args.quick else 200)
    model = load_model(DEFAULT_CONFIG)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    build_s = seed.warm(model)
    tab = seed.table(model, False)
    old = old_ik()
    A = rng.uniform(-model.limit, model.limit, (n, 4))
    A0 = rng.uniform(-model.limit, model.limit, (n, 4))
    T = m.fk_positions(model, A, swab_held=False)
    poses = [m.tool_pose(model, a) for a in A]
    near = np.clip(A + rng.normal(0, math.radians(1.0), A.shape), -model.limit, model.limit)
    U, kinds = unreachable_targets(model, max(30, n // 10), rng)
    rows: list[dict[str, Any]] = []

    def new_pos(k: int, a0: np.ndarray | None = None) -> tuple[bool, float]:
        r = ik.solve_ik(model, T[k], alpha0=a0)
        return r.reachable, r.position_residual_mm

    rows.append(run("solve_ik cold (alpha0 omitted)", list(range(n)), new_pos))
    rows.append(run("solve_ik from a random alpha0", list(range(n)), lambda k: new_pos(k, A0[k])))
    def old_pos(k: int) -> tuple[bool, float]:
        r = old.solve_ik(model, T[k])
        return r.reachable, r.position_residual_mm

    rows.append(run(f"OLD solve_ik cold ({BASELINE})", list(range(nb)), old_pos))
    rows.append(run("scipy least_squares from zero (plain)", list(range(nb)),
                    lambda k: (lambda e: (e <= POS_TOL_MM, e))(scipy_plain(model, T[k])[1])))  # fmt: skip
    rows.append(run("new solve_ik on the same targets", list(range(nb)), new_pos))

    def dir_new(k: int, mod: Any = ik) -> tuple[bool, float]:
        r = mod.solve_ik(model, poses[k][:3, 3], direction=poses[k][:3, 2])
        return r.reachable, r.position_residual_mm

    rows.append(run("solve_ik with direction, cold", list(range(min(n, 500))), dir_new))
    rows.append(run(f"OLD solve_ik with direction ({BASELINE})", list(range(nb)), lambda k: dir_new(k, old)))

    def track(k: int, mod: Any = ik) -> tuple[bool, float]:
        r = mod.track_ik(model, T[k], near[k])
        return r.reachable, r.position_residual_mm

    rows.append(run("track_ik from ~1 deg away", list(range(n)), track))
    rows.append(run(f"OLD track_ik ({BASELINE})", list(range(nb)), lambda k: track(k, old)))

    bound_hits = 0

    def unreach(k: int, mod: Any = ik) -> tuple[bool, float]:
        r = mod.solve_ik(model, U[k])
        named = "outside the workspace" in r.reason and "nearest reachable tool point" in r.reason
        return (not r.reachable) and named, r.position_residual_mm

    by_bound = [k for k in range(len(U)) if ik._beyond(tab, U[k], float(tab.tree.query(U[k])[0]), POS_TOL_MM)]
    bound_hits = len(by_bound)
    rest = [k for k in range(len(U)) if k not in set(by_bound)]
    rows.append(run("unreachable: rejected with the nearest point", list(range(len(U))), unreach,
                    rejected_by_bound=bound_hits, kinds={k: kinds.count(k) for k in set(kinds)}))  # fmt: skip
    rows.append(run("  of which proven by the bound", by_bound, unreach))
    proofs = [0, 0]
    real_proof = ik._proven_out

    def counting(*a: Any) -> Any:
        r = real_proof(*a)
        proofs[0] += 1
        proofs[1] += bool(r[0])
        return r

    ik._proven_out = counting  # type: ignore[assignment]
    try:
        rows.append(run("  of which not (tries, the cell bound, the nearest point)", rest, unreach))
    finally:
        ik._proven_out = real_proof  # type: ignore[assignment]
    rows[-1].update(cell_bound_asked=proofs[0], cell_bound_proved=proofs[1])
    ub = list(range(min(len(U), nb // 4 or 1)))
    rows.append(run(f"OLD unreachable ({BASELINE})", ub, lambda k: unreach(k, old)))
    rows.append(run("scipy least_squares on the unreachable", ub,
                    lambda k: (lambda e: (e > POS_TOL_MM, e))(scipy_plain(model, U[k])[1])))  # fmt: skip
    # Issue 14's bug 2: reachable position, impossible direction.
    rows.append(run("direction not achievable ([0,0,255] pointing down)", list(range(20)),
                    lambda k: (lambda r: ("direction not achievable" in r.reason, r.position_residual_mm))(
                        ik.solve_ik(model, [0, 0, 255], direction=[0, 0, -1]))))  # fmt: skip

    # Load-independent work: tool-pose+Jacobian evaluations per call (counted in a separate, untimed pass).
    calls = [0]
    real = fastkin.pose_jacobian

    def counted(*a: Any) -> Any:
        calls[0] += 1
        return real(*a)

    work: dict[str, dict[str, float]] = {}
    for name, items, fn in (("solve_ik cold", list(range(n)), new_pos), ("track_ik", list(range(n)), track),
                            ("unreachable", list(range(len(U))), unreach)):  # fmt: skip
        per = []
        for mod in (iksolve, ik):
            mod.pose_jacobian = counted  # type: ignore[attr-defined]
        try:
            for it in items:
                calls[0] = 0
                fn(it)
                per.append(calls[0])
        finally:
            for mod in (iksolve, ik):
                mod.pose_jacobian = real  # type: ignore[attr-defined]
        work[name] = {"median": float(np.median(per)), "p99": float(np.percentile(per, 99)), "max": float(max(per))}
    t_pj = min(timeit_us(lambda: real(tab.chain, [0.3, -0.2, 0.5, 0.1])) for _ in range(5))

    by = {r["name"]: r for r in rows}
    new_same = by["new solve_ik on the same targets"]
    ratios = {
        "vs_scipy_median": by["scipy least_squares from zero (plain)"]["median_ms"] / new_same["median_ms"],
        "vs_old_median": by[f"OLD solve_ik cold ({BASELINE})"]["median_ms"] / new_same["median_ms"],
    }
    w = max(len(r["name"]) for r in rows)
    print(f"{'benchmark':<{w}}  {'n':>5}  {'median':>8}  {'p90':>8}  {'p99':>8}  {'max':>8}  {'ok %':>6}  max pos err")
    for r in rows:
        print(f"{r['name']:<{w}}  {r['n']:>5}  {r['median_ms']:>8.3f}  {r['p90_ms']:>8.3f}  {r['p99_ms']:>8.3f}  "
              f"{r['max_ms']:>8.3f}  {r['success_pct']:>6.1f}  {r['max_pos_err_mm']:.2e} mm")  # fmt: skip
    print(f"(ms) seed tables built in {build_s:.3f} s; margin {tab.margin_mm:.1f} mm; "
          f"{bound_hits}/{len(U)} unreachable rejected by the bound before any iteration; of the other "
          f"{len(rest)}, the cell bound (ikbound) proved {proofs[1]} (asked {proofs[0]} times)")
    print(f"new solve_ik median: {ratios['vs_scipy_median']:.1f}x faster than plain scipy, "
          f"{ratios['vs_old_median']:.1f}x faster than the old solver (same targets, same run)")
    for name, wk in work.items():
        print(f"{name}: {wk['median']:.0f} / {wk['p99']:.0f} / {wk['max']:.0f} pose+Jacobian evaluations per call "
              f"(median / p99 / max), each {t_pj:.1f} us here (not counting the cell bound's vectorised ones)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
            "seed": args.seed, "quick": args.quick, "baseline_commit": BASELINE, "loadavg": os.getloadavg(),
            "seed_build_s": build_s, "seed_configurations": len(tab.alpha), "margin_mm": tab.margin_mm,
            "wall_s": time.perf_counter() - t0, "pose_jacobian_us": t_pj}  # fmt: skip
    out.write_text(json.dumps({"meta": meta, "ratios": ratios, "work": work, "results": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
