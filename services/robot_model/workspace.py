"""Workspace sampling, ranges, the paper sec. 3.3 comparison and PNG plots (CLI: --out docs/img)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from services.robot_model import model as m
from services.robot_model import paper, series
from services.robot_model.robot import DEFAULT_CONFIG, FloatArray, RobotModel, load_robot

# Paper sec. 3.3, as printed (mm).
PAPER_SEC33: dict[str, tuple[float, float]] = {
    "l1": (35.61, 75.47),
    "l2": (35.61, 75.47),
    "l3": (95.15, 135.01),
    "l4": (95.15, 135.01),
    "x": (-104.48, 104.48),
    "y": (-44.71, 44.71),
    "z": (40.03, 124.0),
}


def _rng(v: FloatArray) -> list[float]:
    return [float(np.min(v)), float(np.max(v))]


def series_grid(model: RobotModel, n: int = 341, lo_deg: float = -85.0) -> FloatArray:
    hi = math.degrees(float(min(model.limit[0], model.limit[1])))
    g = np.radians(np.linspace(max(lo_deg, -hi), hi, n))
    return np.column_stack([v.ravel() for v in np.meshgrid(g, g)])


def series_workspace(model: RobotModel, n: int = 341) -> dict[str, Any]:
    """Series unit (sections 1-2, 3-4 straight) on an n x n grid, over -85..85 and over 0..85 deg."""
    out: dict[str, Any] = {}
    for label, lo in (("pm85", -85.0), ("0_to_85", 0.0)):
        A = series_grid(model, n, lo)
        P = series.series_fk(model, A)
        L = m.cable_lengths_batch(model, np.column_stack([A, np.zeros((len(A), 2))]))
        r = {k: _rng(P[:, i]) for i, k in enumerate("xyz")}
        r.update({model.cable_names[c]: _rng(L[:, c]) for c in range(4)})
        iz = int(np.argmin(P[:, 2]))
        r["z_min_at_deg"] = np.degrees(A[iz]).round(3).tolist()
        out[label] = r
    # The paper's l3/l4 numbers are what you get with section 1 held at |alpha1| = 85 deg.
    lim = float(model.limit[0])
    g = np.linspace(-lim, lim, 341)
    A = np.column_stack([np.full_like(g, lim), g, np.zeros_like(g), np.zeros_like(g)])
    L = m.cable_lengths_batch(model, A)
    out["alpha1_at_85"] = {model.cable_names[c]: _rng(L[:, c]) for c in (2, 3)}
    out["z_at_85_0"] = float(series.series_fk(model, [lim, 0.0])[0, 2])
    return out


def robot_workspace(model: RobotModel, n_random: int = 200_000, seed: int = 0) -> dict[str, Any]:
    """Full robot: random joint samples plus a 9^4 grid (it holds the corners, where extremes sit)."""
    rng = np.random.default_rng(seed)
    g = np.linspace(-1.0, 1.0, 9)
    grid = np.stack(np.meshgrid(g, g, g, g), axis=-1).reshape(-1, 4)
    A = np.vstack([rng.uniform(-1.0, 1.0, (n_random, 4)), grid]) * model.limit
    tip = m.fk_positions(model, A)
    L = m.cable_lengths_batch(model, A)
    out: dict[str, Any] = {"samples": len(A), "seed": seed}
    out["tip"] = {k: _rng(tip[:, i]) for i, k in enumerate("xyz")}
    for held in (False, True):
        tool = m.fk_positions(model, A, swab_held=held)
        out["tool_swab" if held else "tool"] = {k: _rng(tool[:, i]) for i, k in enumerate("xyz")}
    out["cables"] = {model.cable_names[c]: _rng(L[:, c]) for c in range(L.shape[1])}
    out["reach_mm"] = _rng(np.linalg.norm(tip, axis=1))
    return out


def paper_variant(model: RobotModel, radius_mm: float) -> RobotModel:
    """Same robot with unit I's cables at another radius: only to explain the paper's numbers."""
    robot = model.robot
    secs = [
        msgspec.structs.replace(s, cables=[msgspec.structs.replace(c, radius_mm=radius_mm) for c in s.cables])
        if i < 2
        else s
        for i, s in enumerate(robot.sections)
    ]
    return RobotModel.from_robot(msgspec.structs.replace(robot, sections=secs))


def paper_comparison(model: RobotModel) -> dict[str, Any]:
    """Sec. 3.3 numbers beside the model's, plus the r the paper's cable numbers imply."""
    ws = series_workspace(model)
    implied = paper.implied_cable_radius(PAPER_SEC33["l1"][0], PAPER_SEC33["l2"][1], model)
    variant = series_workspace(paper_variant(model, round(implied["radius_mm"], 2)), n=171)
    names = model.cable_names
    rows = {}
    for key, (lo, hi) in PAPER_SEC33.items():
        cname = names[int(key[1]) - 1] if key.startswith("l") else key
        rows[key] = {"paper": [lo, hi], "model_pm85": ws["pm85"][cname], "model_0_to_85": ws["0_to_85"][cname]}
        if key in ("l3", "l4"):
            rows[key]["model_alpha1_at_85"] = ws["alpha1_at_85"][cname]
            rows[key]["r_implied_alpha1_at_85"] = variant["alpha1_at_85"][cname]
        elif key.startswith("l"):
            rows[key]["r_implied_pm85"] = variant["pm85"][cname]
    rows["z"]["model_z_at_85_0"] = ws["z_at_85_0"]
    rows["z"]["model_z_min_at_deg"] = ws["pm85"]["z_min_at_deg"]
    return {"rows": rows, "implied_from_l1_l2": implied}


def plot_workspace(points: FloatArray, title: str, path: Path, max_points: int = 6000) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = points
    if len(p) > max_points:
        p = p[np.random.default_rng(0).choice(len(p), max_points, replace=False)]
    fig = plt.figure(figsize=(12, 9))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=0.5, c=p[:, 2], cmap="viridis")
    ax.set_xlabel("x mm")
    ax.set_ylabel("y mm")
    ax.set_zlabel("z mm")
    for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 2)), start=2):
        a = fig.add_subplot(2, 2, k)
        a.scatter(p[:, i], p[:, j], s=0.3, c=p[:, 2], cmap="viridis")
        a.set_xlabel(f"{'xyz'[i]} mm")
        a.set_ylabel(f"{'xyz'[j]} mm")
        a.set_aspect("equal")
        a.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)


def plot_fit_errors(model: RobotModel, fits: paper.PaperFits, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lim = float(model.limit[1])
    a = np.linspace(-lim, lim, 1001)
    err46 = np.abs(np.polyval(fits.p46, paper.y_exact(model, a)) - a)
    A = series_grid(model, 161)
    P = series.series_fk(model, A)
    fitted = np.clip(paper.paper_ik(fits, P), -model.limit[:2], model.limit[:2])
    tip = np.linalg.norm(series.series_fk(model, fitted) - P, axis=1).reshape(161, 161)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    ax1.semilogy(np.degrees(a), np.maximum(err46, 1e-12))
    ax1.axvspan(0, 85, color="g", alpha=0.1, label="fitted range 0..85 deg")
    ax1.set_xlabel("alpha2 deg")
    ax1.set_ylabel("|alpha2 fit - exact| rad")
    ax1.set_title("eq. (46) alpha2(y), degree 9")
    ax1.legend()
    im = ax2.imshow(np.log10(np.maximum(tip, 1e-6)), origin="lower", extent=(-85, 85, -85, 85), cmap="magma")
    ax2.set_xlabel("alpha1 deg")
    ax2.set_ylabel("alpha2 deg")
    ax2.set_title("tip error of eqs. (46)+(47) IK, log10 mm")
    fig.colorbar(im, ax=ax2)
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default=str(DEFAULT_CONFIG))
    ap.add_argument("--out", default=None, help="directory for PNG plots (omit: numbers only)")
    ap.add_argument("--samples", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    model = RobotModel.from_robot(load_robot(args.config))
    fits = paper.fit_paper(model)
    result: dict[str, Any] = {
        "series_unit": series_workspace(model),
        "robot": robot_workspace(model, args.samples, args.seed),
        "paper_sec33": paper_comparison(model),
        "paper_fits_error": paper.fit_errors(model, fits),
    }
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        S = series_grid(model, 201)
        plot_workspace(series.series_fk(model, S), "Series unit I tip workspace (alpha1, alpha2 in +/-85 deg)",
                       out / "workspace_series_unit.png")  # fmt: skip
        A = np.random.default_rng(args.seed).uniform(-1, 1, (20000, 4)) * model.limit
        plot_workspace(m.fk_positions(model, A), "Full robot tip workspace (4 sections, +/-85 deg)",
                       out / "workspace_robot.png")  # fmt: skip
        plot_fit_errors(model, fits, out / "paper_fit_errors.png")
        result["plots"] = sorted(str(p) for p in out.glob("*.png"))
    json.dump(result, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
