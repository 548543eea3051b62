"""IK inner loops on plain floats: bounded Levenberg-Marquardt, and Newton steps along the redundancy."""

from __future__ import annotations

import math

from services.robot_model.fastkin import Chain, Vec3, pose_jacobian
from services.robot_model.iklinalg import (
    MAX_STEP_RAD,
    Vec,
    clamp_step,
    dot,
    min_norm,
    null_vector,
    solve_small,
    sub,
)
from services.robot_model.robot import N_SECTIONS

# Position residual (mm) at which a solve has converged: near the float precision of a 260 mm arm.
CONVERGED_MM = 1e-11
# lm_position(stall_abort=True): this many steps in a row that do not halve a distance above STALL_MM.
STALLS = 2
STALL_MM = 1e-3
# along(): a walk ends when its curve gradient (goal) or step (direction) is below this (rad).
WALK_DONE_RAD = 1e-8
# along(far_after=k): still this far off after k steps, the start is not converging.
FAR_MM = 1.0
# nearest(): converged when the projected gradient of |p - t|^2 / 2 is below this times (1 + distance) (mm^2/rad):
# the angles are then within about 1e-10 rad of the local minimum, the distance within far less than 1e-9 mm.
NEAREST_GTOL = 1e-7
# nearest(): after a step shorter than this the second-derivative term of the Hessian is kept (4 Jacobians less).
REUSE_HESSIAN_RAD = 0.05
# Interior steps: starts this far inside the limits; a joint's step shrinks within this of the limit.
INTERIOR_INSET_RAD = 0.02
INTERIOR_SCALE_RAD = 0.2


def lm_position(
    ch: Chain, a: Vec, t: Vec3, iters: int = 40, stall_abort: bool = False, interior: bool = False
) -> tuple[Vec, Vec3, float]:
    """Bounded LM on |p(a) - t|^2: minimum-norm Gauss-Newton steps (damped only when one fails).

    Two ways to respect the joint limits. Projected (default): a step is clipped at the box and a joint
    on its limit whose gradient points outward is held there; quadratic when the solution has a joint
    on its limit. Interior: the start is pulled inside, each joint's step is scaled by its room toward
    the limit it heads for (affine scaling, as in scipy's trf) and a step stops short of the box, so the
    redundancy steers joints away from their limits instead of pinning them at a false minimum.
    stall_abort gives up after STALLS steps in a row that do not halve a distance above STALL_MM: a
    start headed for a local minimum (a singular boundary point still loses 3/4 of it per step).
    Returns the angles, the tool point and the distance.
    """
    lim = ch.lim
    inset = INTERIOR_INSET_RAD if interior else 0.0
    x = [min(max(v, inset - lo), lo - inset) for v, lo in zip(a, lim, strict=True)]
    p, _, J, _ = pose_jacobian(ch, x)
    r = sub(p, t)
    cost = dot(r, r)
    mu_rel = 1e-12
    stalls = 0
    for _ in range(iters):
        if cost <= CONVERGED_MM * CONVERGED_MM:
            break
        g = [dot(J[j], r) for j in range(N_SECTIONS)]
        wt: Vec | None = None
        if interior:
            free = list(range(N_SECTIONS))
            # Room toward the bound the descent direction -g heads for, relative to INTERIOR_SCALE_RAD.
            wt = [min(1.0, ((lim[j] - x[j]) if g[j] < 0 else (x[j] + lim[j])) / INTERIOR_SCALE_RAD) ** 2
                  for j in range(N_SECTIONS)]  # fmt: skip
        else:
            free = [j for j in range(N_SECTIONS)
                    if not ((x[j] >= lim[j] and g[j] < 0) or (x[j] <= -lim[j] and g[j] > 0))]  # fmt: skip
            if not free:
                break
        tr = sum(dot(J[j], J[j]) for j in free)
        d = min_norm(J, free, r, mu_rel * tr, wt)
        if d is None:
            mu_rel = max(mu_rel * 100.0, 1e-8)
            continue
        d = clamp_step(d)
        if interior:
            frac = 1.0
            for j in range(N_SECTIONS):
                room = (lim[j] - x[j]) if d[j] > 0 else (x[j] + lim[j])
                if abs(d[j]) > 0.95 * room:
                    frac = min(frac, 0.95 * room / abs(d[j]))
            xn = [x[j] + frac * d[j] for j in range(N_SECTIONS)]
        else:
            xn = [min(max(x[j] + d[j], -lim[j]), lim[j]) for j in range(N_SECTIONS)]
        pn, _, Jn, _ = pose_jacobian(ch, xn)
        rn = sub(pn, t)
        cn = dot(rn, rn)
        stalls = stalls + 1 if cn > 0.25 * cost and cn > STALL_MM * STALL_MM else 0
        if stall_abort and stalls >= STALLS:
            break
        if cn < cost:
            small = cost - cn <= 1e-15 * cost and max(abs(xn[j] - x[j]) for j in range(N_SECTIONS)) < 1e-12
            x, p, J, r, cost = xn, pn, Jn, rn, cn
            mu_rel = max(mu_rel * 0.1, 1e-12)
            if small:
                break
        else:
            mu_rel *= 100.0
            if mu_rel > 1e6:
                break
    return x, p, math.sqrt(cost)


def lm_pose(ch: Chain, a: Vec, t: Vec3, u: Vec3, w: float, iters: int = 40) -> tuple[Vec, Vec3, Vec3]:
    """Bounded LM on |p - t|^2 + w^2 |z - u|^2 (4 angles, 6 residuals); returns angles, point, z axis.

    Gives up like lm_position(stall_abort=True): a pose out of reach is settled elsewhere (ik._pose).
    """
    lim = ch.lim
    x = [min(max(v, -lo), lo) for v, lo in zip(a, lim, strict=True)]

    def evaluate(xv: Vec) -> tuple[Vec3, Vec3, list[list[float]], list[float], float]:
        p, z, Jp, Jz = pose_jacobian(ch, xv)
        res = [p[0] - t[0], p[1] - t[1], p[2] - t[2], w * (z[0] - u[0]), w * (z[1] - u[1]), w * (z[2] - u[2])]
        cols = [[*Jp[j], w * Jz[j][0], w * Jz[j][1], w * Jz[j][2]] for j in range(N_SECTIONS)]
        return p, z, cols, res, sum(v * v for v in res)

    p, z, J, r, cost = evaluate(x)
    mu = 1e-9
    stalls = 0
    for _ in range(iters):
        if cost <= CONVERGED_MM * CONVERGED_MM:
            break
        g = [sum(J[j][k] * r[k] for k in range(6)) for j in range(N_SECTIONS)]
        free = [j for j in range(N_SECTIONS) if not ((x[j] >= lim[j] and g[j] < 0) or (x[j] <= -lim[j] and g[j] > 0))]
        if not free:
            break
        H = [[sum(J[i][k] * J[j][k] for k in range(6)) for j in free] for i in free]
        floor = 1e-12 * sum(H[q][q] for q in range(len(free)))
        for q in range(len(free)):
            H[q][q] = H[q][q] * (1.0 + mu) + floor
        dF = solve_small(H, [-g[j] for j in free])
        if dF is None:
            mu = max(mu * 100.0, 1e-6)
            continue
        d = [0.0] * N_SECTIONS
        for q, j in enumerate(free):
            d[j] = dF[q]
        d = clamp_step(d)
        xn = [min(max(x[j] + d[j], -lim[j]), lim[j]) for j in range(N_SECTIONS)]
        pn, zn, Jn, rn, cn = evaluate(xn)
        stalls = stalls + 1 if cn > 0.25 * cost and cn > STALL_MM * STALL_MM else 0
        if stalls >= STALLS:
            break
        if cn < cost:
            small = cost - cn <= 1e-15 * cost and max(abs(xn[j] - x[j]) for j in range(N_SECTIONS)) < 1e-12
            x, p, z, J, r, cost = xn, pn, zn, Jn, rn, cn
            mu = max(mu * 0.1, 1e-12)
            if small:
                break
        else:
            mu *= 100.0
            if mu > 1e8:
                break
    return x, p, z


def _lambda_range(x: Vec, d0: Vec, n: Vec, lim: tuple[float, ...]) -> tuple[float, float]:
    """Range of lam keeping x + d0 + lam n inside the joint box (d0 already inside)."""
    lo, hi = -math.inf, math.inf
    for j in range(N_SECTIONS):
        if abs(n[j]) < 1e-15:
            continue
        a, b = (-lim[j] - x[j] - d0[j]) / n[j], (lim[j] - x[j] - d0[j]) / n[j]
        if a > b:
            a, b = b, a
        lo, hi = max(lo, a), min(hi, b)
    return min(lo, 0.0), max(hi, 0.0)


def along(
    ch: Chain, a: Vec, t: Vec3, goal: Vec | None = None, u: Vec3 | None = None, iters: int = 30,
    far_after: int = 0,
) -> tuple[Vec, Vec3, Vec3, float]:
    """Newton steps that keep p(a) = t while moving along the redundancy toward goal or the direction u.

    far_after > 0: give up when the position is still more than FAR_MM off after that many steps (a
    start that has not converged by then is headed for a limit or a local minimum; LM takes over).

    Each step is d = d0 + lam n: d0 the minimum-norm position correction, n the null vector of the
    position Jacobian, lam minimising |a + d - goal|^2 (exact) or |z + Jz d - u|^2 (Gauss-Newton).
    Returns the angles, the tool point, the tool z axis and the position error.
    """
    lim = ch.lim
    x = list(a)
    p, z, J, Jz = pose_jacobian(ch, x)
    n_prev: Vec | None = None
    s_prev = g_prev = s_acc = 0.0
    for k in range(iters):
        r = sub(p, t)
        if far_after and k >= far_after and dot(r, r) > FAR_MM * FAR_MM:
            break
        n = null_vector(J)
        d0 = min_norm(J, list(range(N_SECTIONS)), r, 0.0)
        if n is None or d0 is None:
            break
        if n_prev is not None and sum(n[j] * n_prev[j] for j in range(N_SECTIONS)) < 0:
            n = [-v for v in n]  # keep one orientation of the curve so arc lengths add up
        n_prev = n
        d0 = clamp_step(d0)
        if goal is not None:
            # g = d/ds of |a - goal|^2 / 2 along the curve (d0 is orthogonal to n). The plain tangent step
            # -g is linear where the curve bends; a secant on g makes it superlinear.
            g = sum(n[j] * (x[j] - goal[j]) for j in range(N_SECTIONS))
            h = (g - g_prev) / (s_acc - s_prev) if k > 0 and s_acc != s_prev else 1.0
            lam = -g / min(max(h, 0.2), 5.0)
            s_prev, g_prev = s_acc, g
            walked = abs(g) < WALK_DONE_RAD
        else:
            assert u is not None
            jn = [sum(Jz[j][k] * n[j] for j in range(N_SECTIONS)) for k in range(3)]
            e = [z[k] - u[k] + sum(Jz[j][k] * d0[j] for j in range(N_SECTIONS)) for k in range(3)]
            nn = jn[0] * jn[0] + jn[1] * jn[1] + jn[2] * jn[2]
            lam = -(jn[0] * e[0] + jn[1] * e[1] + jn[2] * e[2]) / nn if nn > 1e-18 else 0.0
            walked = abs(lam) < WALK_DONE_RAD
        if any(abs(x[j] + d0[j]) > lim[j] for j in range(N_SECTIONS)):
            break  # the correction itself needs a joint beyond its limit: the curve ends here
        lo, hi = _lambda_range(x, d0, n, lim)
        lam = min(max(lam, lo, -MAX_STEP_RAD), hi, MAX_STEP_RAD)
        if walked or abs(lam) < 1e-15:
            if dot(r, r) <= CONVERGED_MM * CONVERGED_MM:
                break  # at the goal's foot on the curve, and on the target
            lam = 0.0  # only the position correction is left
        s_acc += lam
        xn = [min(max(x[j] + d0[j] + lam * n[j], -lim[j]), lim[j]) for j in range(N_SECTIONS)]
        step = max(abs(xn[j] - x[j]) for j in range(N_SECTIONS))
        x = xn
        p, z, J, Jz = pose_jacobian(ch, x)
        if step < 1e-12:
            break
    for _ in range(3):
        # A walk cut short by the step budget leaves the last tangent step's (second-order) position error.
        r = sub(p, t)
        if dot(r, r) <= CONVERGED_MM * CONVERGED_MM:
            break
        d = min_norm(J, list(range(N_SECTIONS)), r, 0.0)
        if d is None or any(abs(x[j] + d[j]) > lim[j] for j in range(N_SECTIONS)):
            break
        x = [x[j] + d[j] for j in range(N_SECTIONS)]
        p, z, J, Jz = pose_jacobian(ch, x)
    r = sub(p, t)
    return x, p, z, math.sqrt(dot(r, r))


def walk_left(ch: Chain, a: Vec, goal: Vec) -> float:
    """|d/ds of |a - goal|^2 / 2| along the solution curve at a: zero where along() has finished."""
    n = null_vector(pose_jacobian(ch, a)[2])
    return 0.0 if n is None else abs(sum(n[j] * (a[j] - goal[j]) for j in range(N_SECTIONS)))


def nearest(ch: Chain, a: Vec, t: Vec3, iters: int = 30, h: float = 1e-6) -> tuple[Vec, Vec3, float]:
    """Local minimiser of |p(a) - t| in the joint box by damped Newton (the nearest reachable point).

    Far outside the workspace Gauss-Newton (lm_position) is only linear: the residual times the
    surface's curvature is as large as J^T J. The Hessian here adds sum_k r_k d2p_k, from forward
    differences of the exact Jacobian, so it converges in a few steps; the gradient stays exact.
    """
    lim = ch.lim
    x = [min(max(v, -lo), lo) for v, lo in zip(a, lim, strict=True)]
    p, _, J, _ = pose_jacobian(ch, x)
    r = sub(p, t)
    cost = dot(r, r)
    mu = 1e-9
    D: dict[int, list[Vec3]] = {}
    free_was: list[int] = []
    moved = math.inf
    for _ in range(iters):
        g = [dot(J[j], r) for j in range(N_SECTIONS)]
        free = [j for j in range(N_SECTIONS) if not ((x[j] >= lim[j] and g[j] < 0) or (x[j] <= -lim[j] and g[j] > 0))]
        if not free or max(abs(g[j]) for j in free) <= NEAREST_GTOL * (1.0 + math.sqrt(cost)):
            break
        if free == free_was and moved < REUSE_HESSIAN_RAD:
            free = free_was  # close to the last point: its second derivatives serve (a chord step, still fast)
        else:
            D = {}
        for j in free if not D else ():
            xh = list(x)
            xh[j] += h if x[j] + h <= lim[j] else -h
            Jh = pose_jacobian(ch, xh)[2]
            s = (xh[j] - x[j])
            D[j] = [((Jh[i][0] - J[i][0]) / s, (Jh[i][1] - J[i][1]) / s, (Jh[i][2] - J[i][2]) / s) for i in free]
        H = [[dot(J[i], J[j]) + 0.5 * (dot(r, D[j][qi]) + dot(r, D[i][qj])) for qj, j in enumerate(free)]
             for qi, i in enumerate(free)]  # fmt: skip
        scale = max(H[q][q] for q in range(len(free)))
        while True:
            Hm = [[H[i][j] + (mu * scale if i == j else 0.0) for j in range(len(free))] for i in range(len(free))]
            dF = solve_small(Hm, [-g[j] for j in free])
            if dF is not None:
                break
            mu = max(mu * 100.0, 1e-6)  # indefinite (a saddle or a concave stretch): damp toward gradient descent
        d = [0.0] * N_SECTIONS
        for q, j in enumerate(free):
            d[j] = dF[q]
        d = clamp_step(d)
        xn = [min(max(x[j] + d[j], -lim[j]), lim[j]) for j in range(N_SECTIONS)]
        pn, _, Jn, _ = pose_jacobian(ch, xn)
        rn = sub(pn, t)
        cn = dot(rn, rn)
        free_was = free
        if cn <= cost:
            moved = max(abs(xn[j] - x[j]) for j in range(N_SECTIONS))
            done = cost - cn <= 1e-15 * cost or moved < 1e-13
            x, p, J, r, cost = xn, pn, Jn, rn, cn
            mu = max(mu * 0.1, 1e-12)
            if done:
                break
        else:
            moved = 0.0  # still at x: its second derivatives stand
            mu *= 10.0
            if mu > 1e8:
                break
    return x, p, math.sqrt(cost)
