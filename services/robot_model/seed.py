"""IK seeds: a k-d tree over the tool points of a joint grid, built once per model, with a proven reach margin."""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from services.robot_model import fastkin, ikbound
from services.robot_model.robot import N_SECTIONS, FloatArray, RobotModel

log = logging.getLogger(__name__)
_CACHE: dict[str, SeedTable] = {}
_LOCK = threading.RLock()

# About this many grid configurations per table (a few MB; see grid_counts for how they are spread).
GRID_TOTAL = 50_000
# Plus this many low-discrepancy configurations: even seeds in joint space where the grid is coarse.
EXTRA_TOTAL = 2**14
# The direction tree compares positions with direction error scaled by this (mm per unit of |z - u|).
DIR_SCALE_MM = 50.0


@dataclass(frozen=True, eq=False)
class SeedTable:
    """Sampled configurations, their tool points and z axes, and the bounds they prove."""

    alpha: FloatArray  # (N,4) rad, a regular grid over the joint box (limits included)
    points: FloatArray  # (N,3) mm tool points
    axes: FloatArray  # (N,3) tool z axes
    tree: cKDTree  # over points
    margin_mm: float  # every reachable tool point lies within this of some grid point
    reach_mm: float  # every reachable tool point lies within this of the base origin
    chain: fastkin.Chain
    cells: ikbound.Cells  # the grid's per-node Jacobians for the finer proven bound (ikbound.unreachable)
    build_s: float
    _pose: list[cKDTree] = field(default_factory=list)

    def pose_tree(self) -> cKDTree:
        """A tree over [points, DIR_SCALE_MM * axes] for direction requests, built on first use."""
        if not self._pose:
            with _LOCK:
                if not self._pose:
                    self._pose.append(cKDTree(np.hstack([self.points, DIR_SCALE_MM * self.axes])))
        return self._pose[0]


def lever_bounds(model: RobotModel, swab_held: bool) -> FloatArray:
    """rho_i >= |d(tool point)/d(alpha_i)| for every configuration (mm/rad).

    In section i's base frame the column is k_i x (R_i s) + dt_i/da: |R_i s| is at most the path length
    from section i's end to the tool point (a chord is no longer than its arc), and the arc end of
    length S moves at most S/2 per radian (|d/da S int_0^1 (sin as, cos as) ds| <= S int_0^1 s ds), the
    connector d at most d.
    """
    tool = model.cup_mm + (model.swab_mm if swab_held else 0.0)
    seg = model.S + model.d
    above = np.array([seg[i + 1 :].sum() for i in range(N_SECTIONS)]) + tool
    return np.asarray(model.S / 2.0 + model.d + above, dtype=np.float64)


def grid_counts(rho: FloatArray, total: int = GRID_TOTAL) -> list[int]:
    """Points per joint in proportion to its lever bound: that minimises sum(rho_i * spacing_i) for the total.

    Odd counts, so that 0 is a node as well as the limits: the workspace's folds (e.g. sections 2 and 4 on
    their limits, 1 and 3 straight) are reachable only at such configurations, and Newton only creeps
    toward them (the distance shrinks with the square of the angle error), so they need exact seeds.
    """
    scale = (total / float(np.prod(rho))) ** (1.0 / N_SECTIONS)
    return [max(3, 2 * round((scale * float(r) - 1.0) / 2.0) + 1) for r in rho]


def reach_bound(model: RobotModel, swab_held: bool) -> float:
    """The whole path length: no tool point is farther from the base origin."""
    return float((model.S + model.d).sum() + model.cup_mm + (model.swab_mm if swab_held else 0.0))


def model_key(model: RobotModel, swab_held: bool, total: int = GRID_TOTAL) -> str:
    """A hash of everything the table depends on."""
    h = hashlib.sha256()
    for a in (model.S, model.d, model.theta, model.limit):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(repr((model.cup_mm, model.swab_mm, swab_held, total, EXTRA_TOTAL, DIR_SCALE_MM)).encode())
    return h.hexdigest()[:16]


def build(model: RobotModel, swab_held: bool, total: int = GRID_TOTAL) -> SeedTable:
    t0 = time.perf_counter()
    rho = lever_bounds(model, swab_held)
    counts = grid_counts(rho, total)
    axes_1d = [np.linspace(-float(lim), float(lim), n) for lim, n in zip(model.limit, counts, strict=True)]
    grid = np.stack(np.meshgrid(*axes_1d, indexing="ij"), axis=-1).reshape(-1, N_SECTIONS)
    # Extra samples only make the nearest-sample distance smaller, so the grid's margin still holds.
    extra = low_discrepancy(EXTRA_TOTAL, N_SECTIONS) * 2.0 - 1.0
    alpha = np.vstack([grid, extra * model.limit])
    ch = fastkin.chain(model, swab_held)
    points, axes = fastkin.positions_axes(ch, alpha)
    # Any alpha is within half a spacing of a grid node per joint; the mean value theorem along the
    # segment between them bounds the tool point's move by sum(rho_i * half spacing_i).
    half = np.array([float(lim) / (n - 1) for lim, n in zip(model.limit, counts, strict=True)])
    margin = float(rho @ half) * (1.0 + 1e-9)
    table = SeedTable(
        alpha=alpha, points=points, axes=axes, tree=cKDTree(points), margin_mm=margin,
        reach_mm=reach_bound(model, swab_held) * (1.0 + 1e-12), chain=ch,
        cells=ikbound.cells(ch, grid, half), build_s=time.perf_counter() - t0,
    )  # fmt: skip
    log.info("IK seed table: %d configurations, margin %.1f mm, built in %.3f s", len(alpha), margin, table.build_s)
    return table




def low_discrepancy(n: int, dim: int) -> FloatArray:
    """The first n points of the Halton sequence in [0, 1)^dim (radical inverses in the first dim primes).

    Deterministic and numpy only: the scrambled Sobol points it replaces needed scipy.stats (23 MB in the
    kinematics service) and seeded the solver no better (mean pose+Jacobian evaluations per cold solve
    9.29 with these, 9.28 with those, over 3 000 random reachable targets).
    """
    primes = [2, 3, 5, 7, 11, 13, 17, 19][:dim]
    if len(primes) < dim:
        raise ValueError(f"low_discrepancy: at most 8 dimensions, got {dim}")
    out = np.zeros((n, dim), dtype=np.float64)
    for j, b in enumerate(primes):
        k = np.arange(1, n + 1)
        f = 1.0
        while np.any(k > 0):
            f /= b
            out[:, j] += f * (k % b)
            k //= b
    return out


def table(model: RobotModel, swab_held: bool) -> SeedTable:
    """The model's table, built on first use and kept for the process (a few MB, about 0.1 s to build)."""
    cached = getattr(model, "_ik_seed_cache", None)
    if cached is not None and swab_held in cached:
        return cached[swab_held]
    key = model_key(model, swab_held)
    with _LOCK:
        tab = _CACHE.get(key)
        if tab is None:
            tab = _CACHE[key] = build(model, swab_held)
    # RobotModel is frozen; the per-instance memo only saves hashing its arrays on every call.
    if cached is None:
        cached = {}
        object.__setattr__(model, "_ik_seed_cache", cached)
    cached[swab_held] = tab
    return tab


def chain(model: RobotModel, swab_held: bool) -> fastkin.Chain:
    """The model's float constants (track_ik needs no table)."""
    cached = getattr(model, "_ik_chain_cache", None)
    if cached is None:
        cached = {False: fastkin.chain(model, False), True: fastkin.chain(model, True)}
        object.__setattr__(model, "_ik_chain_cache", cached)
    return cached[swab_held]


def warm(model: RobotModel) -> float:
    """Build both tables now (e.g. at service start-up) so no request pays for it; returns seconds."""
    t0 = time.perf_counter()
    table(model, False)
    table(model, True)
    return time.perf_counter() - t0
