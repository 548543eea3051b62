"""Kinematics benchmark: exact IK, full-robot IK and FK against least-squares and paper-polynomial baselines."""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.robot_model import (  # noqa: E402
    ik,
    paper,
    plan,
    series,
)
from services.robot_model import model as m  # noqa: E402
from services.robot_model.robot import DEFAULT_CONFIG, load_model  # noqa: E402


def timed(fn: Callable[[], Any], repeat: int = 1) -> tuple[float, Any]:
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "kinematics.json"))
    ap.add_argument("--n-series", type=int, default=10000)
    ap.add_argument("--n-full", type=int, default=200)
    ap.add_argument("--n-lsq", type=int, default=300, help="targets for the per-point least_squares baseline")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    model = load_model(DEFAULT_CONFIG)
    rng = np.random.default_rng(args.seed)
    lim2 = model.limit[:2]
    rows: list[dict[str, Any]] = []

    def row(name: str, n: int, seconds: float, err: str, **extra: Any) -> None:
        rows.append({"name": name, "n": n, "us_per_item": seconds / n * 1e6, "items_per_s": n / seconds,
                     "max_error": err, **extra})  # fmt: skip

    # --- series unit, whole joint range
    A = rng.uniform(-lim2, lim2, (args.n_series, 2))
    P = series.series_fk(model, A)
    t, r = timed(lambda: series.ik_series(model, P), repeat=3)
    row("series IK exact, vectorised", len(P), t,
        f"{np.abs(r.alpha - A).max():.1e} rad, {r.residual_mm.max():.1e} mm",
        alpha_err_rad=float(np.abs(r.alpha - A).max()), pos_err_mm=float(r.residual_mm.max()))  # fmt: skip

    def lsq_one(p: np.ndarray) -> np.ndarray:
        sol = least_squares(lambda a: series.series_fk(model, a)[0] - p, np.zeros(2), bounds=(-lim2, lim2),
                            xtol=1e-15, ftol=1e-15, gtol=1e-15)  # fmt: skip
        return np.asarray(sol.x)

    k = min(args.n_lsq, len(P))
    t, sols = timed(lambda: np.array([lsq_one(p) for p in P[:k]]))
    pos = np.linalg.norm(series.series_fk(model, sols) - P[:k], axis=1)
    row("series IK scipy least_squares per point (baseline)", k, t,
        f"{np.abs(sols - A[:k]).max():.1e} rad, {pos.max():.1e} mm",
        alpha_err_rad=float(np.abs(sols - A[:k]).max()), pos_err_mm=float(pos.max()))  # fmt: skip

    # --- paper polynomials (eqs. 46, 47): only valid for 0..85 deg, so measure there
    fits = paper.fit_paper(model)
    Ap = rng.uniform(0, lim2, (args.n_series, 2))
    Pp = series.series_fk(model, Ap)
    t, fa = timed(lambda: paper.paper_ik(fits, Pp), repeat=3)
    tip = np.linalg.norm(series.series_fk(model, np.clip(fa, -lim2, lim2)) - Pp, axis=1)
    row("series IK paper polynomials eqs.46+47 (baseline, 0..85 only)", len(Pp), t,
        f"{np.abs(fa - Ap).max():.1e} rad, {tip.max():.2f} mm",
        alpha_err_rad=float(np.abs(fa - Ap).max()), pos_err_mm=float(tip.max()))  # fmt: skip
    t, r = timed(lambda: series.ik_series(model, Pp), repeat=3)
    row("series IK exact on the same 0..85 targets", len(Pp), t,
        f"{np.abs(r.alpha - Ap).max():.1e} rad, {r.residual_mm.max():.1e} mm",
        alpha_err_rad=float(np.abs(r.alpha - Ap).max()), pos_err_mm=float(r.residual_mm.max()))  # fmt: skip

    # --- full robot IK, random targets from random starts
    Af = rng.uniform(-model.limit, model.limit, (args.n_full, 4))
    A0 = rng.uniform(-model.limit, model.limit, (args.n_full, 4))
    targets = m.fk_positions(model, Af, swab_held=False)
    t, res = timed(lambda: [ik.solve_ik(model, p, alpha0=a0) for p, a0 in zip(targets, A0, strict=True)])
    perr = max(x.position_residual_mm for x in res)
    reach = sum(x.reachable for x in res)
    row("full-robot IK solve_ik (random start)", len(res), t, f"{perr:.1e} mm, {reach}/{len(res)} reachable",
        pos_err_mm=float(perr), reachable=int(reach))  # fmt: skip
    near = np.clip(Af + rng.normal(0, 0.02, Af.shape), -model.limit, model.limit)
    t, res = timed(lambda: [ik.track_ik(model, p, a0) for p, a0 in zip(targets, near, strict=True)])
    perr = max(x.position_residual_mm for x in res)
    row("full-robot IK track_ik (start ~1 deg away)", len(res), t, f"{perr:.1e} mm",
        pos_err_mm=float(perr))  # fmt: skip
    poses = [m.tool_pose(model, a) for a in Af[:50]]
    t, res = timed(lambda: [ik.solve_ik(model, T[:3, 3], alpha0=a0, direction=T[:3, 2])
                            for T, a0 in zip(poses, A0, strict=False)])  # fmt: skip
    perr = max(x.position_residual_mm for x in res)
    derr = max(x.direction_residual_rad for x in res)
    row("full-robot IK with direction", len(res), t, f"{perr:.1e} mm, {derr:.1e} rad",
        pos_err_mm=float(perr), dir_err_rad=float(derr))  # fmt: skip

    # --- forward kinematics and cables
    a = Af[0]
    n_single = 2000
    t, _ = timed(lambda: [m.fk(model, a) for _ in range(n_single)])
    row("FK single fk()", n_single, t, "-")
    t, _ = timed(lambda: [m.jacobian(model, a, tool=True) for _ in range(n_single)])
    row("Jacobian single (tool point)", n_single, t, "-")
    t, _ = timed(lambda: [m.cable_lengths(model, a) for _ in range(n_single)])
    row("cable_lengths single", n_single, t, "-")
    L = m.cable_lengths(model, a)
    t, _ = timed(lambda: [m.cable_fk(model, L) for _ in range(n_single)])
    err = np.abs(m.cable_fk(model, L).alpha - a).max()
    row("cable_fk single (closed form)", n_single, t, f"{err:.1e} rad", alpha_err_rad=float(err))
    Ab = rng.uniform(-model.limit, model.limit, (100_000, 4))
    t, Pb = timed(lambda: m.fk_positions(model, Ab), repeat=3)
    ref = np.array([m.fk(model, x)[:3, 3] for x in Ab[:200]])
    row("FK batched fk_positions", len(Ab), t, f"{np.abs(Pb[:200] - ref).max():.1e} mm vs single")

    # --- a planned Cartesian move
    a0 = np.radians([10.0, 20.0, -15.0, 25.0])
    goal = m.tool_pose(model, np.radians([25.0, 5.0, -5.0, 35.0]))[:3, 3]
    t, p = timed(lambda: plan.plan_cartesian(model, a0, goal, max_speed=40, max_accel=200, rate_hz=100))
    end = float(np.linalg.norm(p.tool_point_mm[-1] - goal))
    row("Cartesian plan (per setpoint)", len(p.t_s), t, f"{end:.1e} mm at end", duration_s=p.duration_s)

    w = max(len(r_["name"]) for r_ in rows)
    print(f"{'benchmark':<{w}}  {'n':>7}  {'us/item':>10}  {'items/s':>11}  max error")
    for r_ in rows:
        print(f"{r_['name']:<{w}}  {r_['n']:>7}  {r_['us_per_item']:>10.2f}  {r_['items_per_s']:>11.0f}  "
              f"{r_['max_error']}")  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
            "seed": args.seed}  # fmt: skip
    out.write_text(json.dumps({"meta": meta, "results": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
