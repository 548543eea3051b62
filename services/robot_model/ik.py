"""Inverse kinematics of the full robot: k-d tree seeds, a proven workspace bound, then Newton/LM polish."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model import ikbound, seed
from services.robot_model import iksolve as sv
from services.robot_model import model as m
from services.robot_model.fastkin import Chain, Vec3, pose_jacobian, position
from services.robot_model.ikcheck import MAX_TARGET_MM as MAX_TARGET_MM  # re-exported
from services.robot_model.ikcheck import bounded as _bounded
from services.robot_model.ikcheck import check_direction as _check_direction
from services.robot_model.ikcheck import check_target as _check_target
from services.robot_model.iklinalg import angle
from services.robot_model.robot import N_SECTIONS, FloatArray, RobotModel

POS_SEEDS = 24  # nearest samples considered for a position target (each distinct one is tried in turn)
POSE_SEEDS = 6  # nearest grid samples (position and direction) tried for a pose target
BOUNDED_STARTS = 8  # seeds given to the bounded last resort after a near miss
NEAR_MISS_MM = 1.0  # every seeded try ended this close: maybe a boundary corner, worth the last resort
NEAREST_STARTS = 1  # local minima (the closest tries' ends) polished into the nearest reachable point
A0_NEAR_MM = 20.0  # alpha0 is tried first when its tool point is this close to the target
KAPPA_MM_PER_RAD = 10.0  # seed order: task distance plus this times the joint distance to alpha0
SOLVED_MM = 1e-10  # a start that gets this close ends the search
DISTINCT_RAD = 0.2  # seeds closer than this (max norm) to a tried start or its end are skipped
DIRECT_WALK_ITERS = 12  # steps for the first start's combined converge-and-walk
DIRECT_FAR_AFTER = 4  # ... which gives up when still over iksolve.FAR_MM off after this many
WALK_LEFT_RAD = 1e-6  # a walk toward alpha0 whose curve gradient is still above this goes on
# The cell bound (ikbound) is asked for a proof when the first start's LM fails: most reachable targets are
# solved by then and never pay for it; an unreachable one it proves skips the remaining starts. When no
# sample is within this of the target it is asked before any start (under 1 % of reachable targets).
PROVE_FIRST_MM = 8.0
PROVE_AFTER = 1  # failed distinct starts before the cell bound is asked


@dataclass(frozen=True)
class IkResult:
    alpha: FloatArray  # (4,) rad; the best configuration found even when unreachable
    cable_lengths: FloatArray  # (8,) mm for alpha
    position_residual_mm: float
    direction_residual_rad: float  # 0 when no direction was requested
    reachable: bool
    tool_point: FloatArray  # (3,) tool point alpha reaches: the nearest reachable one if not reachable
    reason: str  # "ok" or why the target is not reachable


def _dist(p: Vec3, t: Vec3) -> float:
    return math.sqrt((p[0] - t[0]) ** 2 + (p[1] - t[1]) ** 2 + (p[2] - t[2]) ** 2)


def _starts(tab: seed.SeedTable, idx: npt.NDArray[np.int64], dist: FloatArray, a0: FloatArray,
            t: Vec3) -> list[list[float]]:  # fmt: skip
    """alpha0 first when it is close, then the seeds by task distance plus a little joint distance."""
    seeds = tab.alpha[idx]
    key = dist + KAPPA_MM_PER_RAD * np.linalg.norm(seeds - a0, axis=1)
    out = [seeds[i].tolist() for i in np.argsort(key, kind="stable")]
    a0l = a0.tolist()
    if _dist(position(tab.chain, a0l), t) <= A0_NEAR_MM:
        out.insert(0, a0l)
    return out


def _beyond(tab: seed.SeedTable, t: FloatArray, nearest_mm: float, pos_tol: float) -> bool:
    """The workspace bound: beyond the path length, or farther than the proven margin from every sample."""
    return float(np.linalg.norm(t)) > tab.reach_mm + pos_tol or nearest_mm > tab.margin_mm + pos_tol


def _outside(tab: seed.SeedTable, t: FloatArray, pos_tol: float) -> bool:
    return _beyond(tab, t, float(tab.tree.query(t)[0]), pos_tol)


def _proven_out(tab: seed.SeedTable, t: FloatArray, pos_tol: float,
                stalled: Vec3 | FloatArray) -> tuple[bool, list[float] | None]:  # fmt: skip
    """The finer bound (ikbound): every grid cell that could reach within pos_tol of t, refined until none
    can. stalled: where a solve ended (or the nearest sample); t minus it is about the outward normal.
    Returns (proven, a closer seed when the search found one)."""
    near = np.asarray(tab.tree.query_ball_point(t, tab.cells.radius_mm + pos_tol), dtype=np.int64)
    v = t - np.asarray(stalled)
    nv = float(np.linalg.norm(v))
    u = v / nv if nv > 0 else None
    proven, best = ikbound.unreachable(tab.cells, tab.chain, tab.alpha, tab.points, near, t, pos_tol, u, nv)
    return proven, None if best is None else best.tolist()


def _local(ch: Chain, start: list[float], t: Vec3) -> tuple[list[float], Vec3, float]:
    """Projected LM (quadratic even when the solution has a joint on its limit); when it stalls short on a
    limit, the interior variant, which steers joints off their limits instead of pinning them there."""
    return _interior(ch, start, t, sv.lm_position(ch, start, t, stall_abort=True))


def _interior(ch: Chain, start: list[float], t: Vec3,
              proj: tuple[list[float], Vec3, float]) -> tuple[list[float], Vec3, float]:  # fmt: skip
    """The interior LM from start when the projected one (its result proj) stalled pinned on a limit."""
    x, p, pe = proj
    # The interior variant only helps where the projected one got pinned on a limit.
    if pe > SOLVED_MM and any(abs(v) >= lo for v, lo in zip(x, ch.lim, strict=True)):
        xi, pi, pei = sv.lm_position(ch, start, t, stall_abort=True, interior=True)
        if pei < pe:
            return xi, pi, pei
    return x, p, pe


def _swap(e: tuple[list[float], Vec3, float]) -> tuple[float, list[float], Vec3]:
    return e[2], e[0], e[1]


def _position(tab: seed.SeedTable, t: FloatArray, a0: FloatArray, pos_tol: float,
              slide: bool) -> tuple[list[float], Vec3, float]:  # fmt: skip
    """Angles, tool point and distance of the best position solution (the nearest point if none)."""
    ch, tt = tab.chain, (float(t[0]), float(t[1]), float(t[2]))
    dist, idx = tab.tree.query(t, k=POS_SEEDS)
    outside = _beyond(tab, t, float(dist[0]), pos_tol)
    ends: list[tuple[float, list[float], Vec3]] = []
    asked = not outside and float(dist[0]) > PROVE_FIRST_MM
    extra: list[float] | None = None
    if asked:
        outside, extra = _proven_out(tab, t, pos_tol, tab.points[idx[0]])
    if not outside:
        starts = _starts(tab, idx, dist, a0, tt)
        if extra is not None:
            starts.insert(1, extra)
        if slide:
            # Converge and walk toward alpha0 at once (the walk's steps also correct the position);
            # the separate LM below only runs when this start does not make it.
            goal = a0.tolist()
            xs, ps, _, pes = sv.along(ch, starts[0], tt, goal=goal, iters=DIRECT_WALK_ITERS,
                                      far_after=DIRECT_FAR_AFTER)  # fmt: skip
            if pes <= SOLVED_MM:
                if sv.walk_left(ch, xs, goal) > WALK_LEFT_RAD:  # the step budget ran out mid-walk
                    xw, pw, _, pew = sv.along(ch, xs, tt, goal=goal)
                    if pew <= SOLVED_MM:
                        xs, ps, pes = xw, pw, pew
                return xs, ps, pes
        seen: list[list[float]] = []
        for start in starts:
            # A start next to one already tried (or to where one ended) follows it into the same
            # local minimum: skip it, so the budget goes to other branches of the solution set.
            if any(max(abs(a - b) for a, b in zip(start, q, strict=True)) < DISTINCT_RAD for q in seen):
                continue
            x, p, pe = sv.lm_position(ch, start, tt, stall_abort=True)
            if not asked and pe > pos_tol and len(ends) + 1 >= PROVE_AFTER:
                asked = True  # once
                outside, extra = _proven_out(tab, t, pos_tol, p)
                if outside:  # no start can reach it: straight to the nearest point from this end
                    ends.append((pe, x, p))
                    break
                if extra is not None:
                    starts.insert(starts.index(start) + 1, extra)  # closer than where this one stalled
            x, p, pe = _interior(ch, start, tt, (x, p, pe))
            ends.append((pe, x, p))
            seen += [start, x]
            if pe <= SOLVED_MM:
                break
        ends.sort(key=lambda e: e[0])
    if not ends or ends[0][0] > pos_tol:
        # Unreachable (or every start stalled): Newton to the nearest point from the most promising.
        firsts = [(float(d), tab.alpha[i].tolist()) for d, i in zip(dist, idx, strict=True)]
        pool = [(e[0], e[1]) for e in ends[:NEAREST_STARTS]] or firsts[:NEAREST_STARTS]
        for _, start in pool:
            x, p, pe = sv.nearest(ch, start, tt)
            ends.append((pe, x, p))
        ends.sort(key=lambda e: e[0])
    if not outside and ends and SOLVED_MM < ends[0][0] <= NEAR_MISS_MM:
        # Rare: a near miss on the boundary, where the distinct seeds stalled in local minima (a corner of the
        # workspace: joints on their limits, the solution set shrunk to a point). Then the seeds skipped as
        # too close to a tried one, in turn, and scipy's bounded trust-region solve from the best end as the
        # slow but sure last resort; farther misses go straight to the nearest point.
        for start in [q for q in starts if q not in seen][:BOUNDED_STARTS]:
            ends.append(_swap(_local(ch, start, tt)))
            if ends[-1][0] <= SOLVED_MM:
                break
        ends.sort(key=lambda e: e[0])
        if ends[0][0] > SOLVED_MM:
            ends.append(_bounded(ch, ends[0][1], tt))
            ends.sort(key=lambda e: e[0])
    pe, x, p = ends[0]
    if SOLVED_MM < pe <= pos_tol:
        # Reached but short of full accuracy (a slow singular approach): finish it without the stall rule.
        xf, pf, pef = sv.lm_position(ch, x, tt, iters=60)
        if pef < pe:
            x, p, pe = xf, pf, pef
    if slide and pe <= pos_tol:
        # The solutions form a curve: walk along it to the point locally nearest alpha0.
        xs, ps, _, pes = sv.along(ch, x, tt, goal=a0.tolist())
        if pes <= max(pe, SOLVED_MM):
            x, p, pe = xs, ps, pes
    return x, p, pe


def solve_ik(
    model: RobotModel,
    target: npt.ArrayLike,
    *,
    alpha0: npt.ArrayLike | None = None,
    direction: npt.ArrayLike | None = None,
    swab_held: bool = False,
    pos_tol_mm: float = 0.01,
    dir_tol_rad: float = math.radians(1.0),
    dir_weight_mm: float = 50.0,
    reg: float = 1e-2,
) -> IkResult:
    """Tool-point IK with optional approach direction (tool z axis), from a cold start or near alpha0.

    Starts come from a k-d tree over a joint grid (services/robot_model/seed.py), and a target farther
    than its proven margin from every sample is rejected before any iteration; see docs/kinematics-ik.md.
    4 angles against 3 position equations: the solutions form a curve, and with reg > 0 the result is
    the point of that curve locally nearest alpha0 (zero when omitted). With a direction, position is
    the hard constraint: a pose within both tolerances of the weighted fit |pos err|^2 +
    (dir_weight_mm*|z - u|)^2 is reachable; otherwise the reason says whether the position is outside
    the workspace (naming the nearest reachable point) or the direction is not achievable there
    (naming the best direction residual found).
    """
    t = _check_target(target)
    u = _check_direction(direction)
    a0 = np.zeros(N_SECTIONS) if alpha0 is None else m.check_alpha(model, alpha0, "alpha0")
    for name, val in (
        ("pos_tol_mm", pos_tol_mm),
        ("dir_tol_rad", dir_tol_rad),
        ("dir_weight_mm", dir_weight_mm),
    ):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be positive and finite, got {val}")
    if not (math.isfinite(reg) and reg >= 0):
        raise ValueError(f"reg must be >= 0 and finite, got {reg}")
    tab = seed.table(model, swab_held)
    if u is None:
        x, p, pe = _position(tab, t, a0, pos_tol_mm, slide=reg > 0)
        return _result(model, x, p, pe, 0.0, pos_tol_mm, dir_tol_rad)
    return _pose(model, tab, t, u, a0, pos_tol_mm, dir_tol_rad, dir_weight_mm)


def _pose(model: RobotModel, tab: seed.SeedTable, t: FloatArray, u: FloatArray, a0: FloatArray,
          pos_tol: float, dir_tol: float, w: float) -> IkResult:  # fmt: skip
    ch = tab.chain
    tt, uu = (float(t[0]), float(t[1]), float(t[2])), (float(u[0]), float(u[1]), float(u[2]))
    if not _outside(tab, t, pos_tol):
        dist, idx = tab.pose_tree().query(np.concatenate([t, seed.DIR_SCALE_MM * u]), k=POSE_SEEDS)
        starts = [tab.alpha[i].tolist() for i in idx]
        p0, z0, _, _ = pose_jacobian(ch, a0.tolist())
        if _dist(p0, tt) + seed.DIR_SCALE_MM * _dist(z0, uu) <= float(dist[0]):
            starts.insert(0, a0.tolist())
        for start in starts:
            x, p, z = sv.lm_pose(ch, start, tt, uu, w)
            pe, de = _dist(p, tt), angle(z, uu)
            if pe <= pos_tol and de <= dir_tol:
                # Position is the hard constraint: make it exact with the spare freedom serving u.
                xs, ps, zs, pes = sv.along(ch, x, tt, u=uu, iters=10)
                des = angle(zs, uu)
                if pes <= min(pe, SOLVED_MM) and des <= dir_tol:
                    x, p, pe, de = xs, ps, pes, des
                return _result(model, x, p, pe, de, pos_tol, dir_tol)
    # No pose within both tolerances: is the position alone reachable?
    x, p, pe = _position(tab, t, a0, pos_tol, slide=False)
    z = pose_jacobian(ch, x)[1]
    if pe <= pos_tol:
        # Best direction on the solution curve from the position solution (a local optimum).
        xs, ps, zs, pes = sv.along(ch, x, tt, u=uu)
        if pes <= pos_tol and angle(zs, uu) < angle(z, uu):
            x, p, z, pe = xs, ps, zs, pes
    return _result(model, x, p, pe, angle(z, uu), pos_tol, dir_tol)


def _result(model: RobotModel, x: list[float], p: Vec3, pe: float, de: float, pos_tol: float,
            dir_tol: float) -> IkResult:  # fmt: skip
    a = np.array(x, dtype=np.float64)
    pt = np.array(p, dtype=np.float64)
    if pe > pos_tol:
        reason = (
            f"target outside the workspace: position residual {pe:.4g} mm > {pos_tol} mm; "
            f"nearest reachable tool point {np.round(pt, 3).tolist()}"
        )
    elif de > dir_tol:
        reason = (
            f"approach direction not achievable at this point (the position is reachable): best direction "
            f"residual found {math.degrees(de):.3f} deg > {math.degrees(dir_tol):.3f} deg"
        )
    else:
        reason = "ok"
    return IkResult(a, m.cable_lengths(model, a), pe, de, reason == "ok", pt, reason)


def track_ik(
    model: RobotModel,
    target: npt.ArrayLike,
    alpha_prev: npt.ArrayLike,
    *,
    direction: npt.ArrayLike | None = None,
    swab_held: bool = False,
    pos_tol_mm: float = 0.01,
    dir_tol_rad: float = math.radians(1.0),
) -> IkResult:
    """IK for a target close to alpha_prev (path following), continuous along a path.

    Position is a hard constraint; a direction is served by the spare degree of freedom as well as
    it can be (iksolve.along) and must end within dir_tol_rad to count as reachable. Falls back to
    solve_ik (position only, from alpha_prev) when the local Newton fails; a fallback whose position
    misses the tolerance is never returned as a solution.
    """
    t = _check_target(target)
    u = _check_direction(direction)
    a0 = m.check_alpha(model, alpha_prev, "alpha_prev")
    ch = seed.chain(model, swab_held)
    tt = (float(t[0]), float(t[1]), float(t[2]))
    uu = None if u is None else (float(u[0]), float(u[1]), float(u[2]))
    if uu is None:
        x, p, pe = sv.lm_position(ch, a0.tolist(), tt, iters=30)
        z = (0.0, 0.0, 1.0)
    else:
        x, p, z, pe = sv.along(ch, a0.tolist(), tt, u=uu)
    if pe > min(pos_tol_mm, 1e-6):
        base = solve_ik(model, t, alpha0=a0, swab_held=swab_held, pos_tol_mm=pos_tol_mm)
        x, p, pe = base.alpha.tolist(), (float(base.tool_point[0]), float(base.tool_point[1]),
                                         float(base.tool_point[2])), base.position_residual_mm  # fmt: skip
        z = pose_jacobian(ch, x)[1]
        if base.reachable and uu is not None:
            xs, ps, zs, pes = sv.along(ch, x, tt, u=uu)
            if pes <= pos_tol_mm:  # the turn must keep the position, or it is not taken
                x, p, z, pe = xs, ps, zs, pes
    de = 0.0 if uu is None else angle(z, uu)
    return _result(model, x, p, pe, de, pos_tol_mm, dir_tol_rad)
