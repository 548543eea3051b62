"""IK inner loops on plain floats: bounded Levenberg-Marquardt, and Newton steps along the redundancy."""

from __future__ import annotations

import math

from services.robot_model.fastkin import Chain, Vec3, pose_jacobian
from services.robot_model.robot import N_SECTIONS

Vec = list[float]
# Position residual (mm) at which a solve has converged: near the float precision of a 260 mm arm.
CONVERGED_MM = 1e-11
# Longest joint step (rad) per iteration: a long linearised step would hop to another branch.
MAX_STEP_RAD = 0.3
# lm_position(stall_abort=True): this many steps in a row that do not halve a distance above STALL_MM.
STALLS = 2
STALL_MM = 1e-3
# along(): a walk ends when its curve gradient (goal) or step (direction) is below this (rad).
WALK_DONE_RAD = 1e-8
# Interior steps: starts this far inside the limits; a joint's step shrinks within this of the limit.
INTERIOR_INSET_RAD = 0.02
INTERIOR_SCALE_RAD = 0.2


def _sub(p: Vec3, t: Vec3) -> Vec3:
    return p[0] - t[0], p[1] - t[1], p[2] - t[2]


def _dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _solve3(A: list[float], b: Vec3) -> Vec3 | None:
    """Symmetric 3x3 A (row-major, 9 floats) x = b by cofactors; None when A is numerically singular."""
    a, b_, c, d, e, f, g, h, i = A
    c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c0 + b_ * c1 + c * c2
    if not abs(det) > 1e-13 * (abs(a) + abs(e) + abs(i)) ** 3:
        return None
    inv = 1.0 / det
    x0 = (c0 * b[0] + (c * h - b_ * i) * b[1] + (b_ * f - c * e) * b[2]) * inv
    x1 = (c1 * b[0] + (a * i - c * g) * b[1] + (c * d - a * f) * b[2]) * inv
    x2 = (c2 * b[0] + (b_ * g - a * h) * b[1] + (a * e - b_ * d) * b[2]) * inv
    return x0, x1, x2


def _min_norm(J: list[Vec3], free: list[int], r: Vec3, mu: float, wt: Vec | None = None) -> Vec | None:
    """d minimising |J_F d + r|^2 + mu |W^-1/2 d|^2 over the free joints: W J_F^T (J_F W J_F^T + mu I)^-1 (-r).

    W = diag(wt) (ones when omitted) is the affine scaling of the interior steps.
    """
    A = [0.0] * 9
    for j in free:
        x, y, z = J[j]
        c = 1.0 if wt is None else wt[j]
        A[0] += c * x * x
        A[1] += c * x * y
        A[2] += c * x * z
        A[4] += c * y * y
        A[5] += c * y * z
        A[8] += c * z * z
    A[3], A[6], A[7] = A[1], A[2], A[5]
    A[0] += mu
    A[4] += mu
    A[8] += mu
    y_ = _solve3(A, (-r[0], -r[1], -r[2]))
    if y_ is None:
        return None
    d = [0.0] * N_SECTIONS
    for j in free:
        d[j] = _dot(J[j], y_) * (1.0 if wt is None else wt[j])
    return d


def _clamp_step(d: Vec) -> Vec:
    big = max(abs(v) for v in d)
    return [v * (MAX_STEP_RAD / big) for v in d] if big > MAX_STEP_RAD else d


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
    r = _sub(p, t)
    cost = _dot(r, r)
    mu_rel = 1e-12
    stalls = 0
    for _ in range(iters):
        if cost <= CONVERGED_MM * CONVERGED_MM:
            break
        g = [_dot(J[j], r) for j in range(N_SECTIONS)]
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
        tr = sum(_dot(J[j], J[j]) for j in free)
        d = _min_norm(J, free, r, mu_rel * tr, wt)
        if d is None:
            mu_rel = max(mu_rel * 100.0, 1e-8)
            continue
        d = _clamp_step(d)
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
        rn = _sub(pn, t)
        cn = _dot(rn, rn)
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


def _det3(u: Vec3, v: Vec3, w: Vec3) -> float:
    return u[0] * (v[1] * w[2] - v[2] * w[1]) - v[0] * (u[1] * w[2] - u[2] * w[1]) + w[0] * (u[1] * v[2] - u[2] * v[1])


def null_vector(J: list[Vec3]) -> Vec | None:
    """Unit n with J n = 0 for a rank-3 3x4 J (signed 3x3 minors); None when J is rank-deficient."""
    c0, c1, c2, c3 = J
    n = [_det3(c1, c2, c3), -_det3(c0, c2, c3), _det3(c0, c1, c3), -_det3(c0, c1, c2)]
    norm = math.sqrt(sum(v * v for v in n))
    scale = sum(_dot(c, c) for c in J) ** 1.5
    if not norm > 1e-9 * scale:
        return None
    return [v / norm for v in n]


def _solve_small(H: list[list[float]], b: Vec) -> Vec | None:
    """H x = b for a small SPD H by Cholesky; None when H is not numerically positive definite."""
    k = len(b)
    L = [[0.0] * k for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            s = H[i][j] - sum(L[i][m] * L[j][m] for m in range(j))
            if i == j:
                if not s > 1e-300:
                    return None
                L[i][i] = math.sqrt(s)
            else:
                L[i][j] = s / L[j][j]
    y = [0.0] * k
    for i in range(k):
        y[i] = (b[i] - sum(L[i][m] * y[m] for m in range(i))) / L[i][i]
    x = [0.0] * k
    for i in range(k - 1, -1, -1):
        x[i] = (y[i] - sum(L[m][i] * x[m] for m in range(i + 1, k))) / L[i][i]
    return x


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
        dF = _solve_small(H, [-g[j] for j in free])
        if dF is None:
            mu = max(mu * 100.0, 1e-6)
            continue
        d = [0.0] * N_SECTIONS
        for q, j in enumerate(free):
            d[j] = dF[q]
        d = _clamp_step(d)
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
    ch: Chain, a: Vec, t: Vec3, goal: Vec | None = None, u: Vec3 | None = None, iters: int = 30
) -> tuple[Vec, Vec3, Vec3, float]:
    """Newton steps that keep p(a) = t while moving along the redundancy toward goal or the direction u.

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
        r = _sub(p, t)
        n = null_vector(J)
        d0 = _min_norm(J, list(range(N_SECTIONS)), r, 0.0)
        if n is None or d0 is None:
            break
        if n_prev is not None and sum(n[j] * n_prev[j] for j in range(N_SECTIONS)) < 0:
            n = [-v for v in n]  # keep one orientation of the curve so arc lengths add up
        n_prev = n
        d0 = _clamp_step(d0)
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
            if _dot(r, r) <= CONVERGED_MM * CONVERGED_MM:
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
        r = _sub(p, t)
        if _dot(r, r) <= CONVERGED_MM * CONVERGED_MM:
            break
        d = _min_norm(J, list(range(N_SECTIONS)), r, 0.0)
        if d is None or any(abs(x[j] + d[j]) > lim[j] for j in range(N_SECTIONS)):
            break
        x = [x[j] + d[j] for j in range(N_SECTIONS)]
        p, z, J, Jz = pose_jacobian(ch, x)
    r = _sub(p, t)
    return x, p, z, math.sqrt(_dot(r, r))


def walk_left(ch: Chain, a: Vec, goal: Vec) -> float:
    """|d/ds of |a - goal|^2 / 2| along the solution curve at a: zero where along() has finished."""
    n = null_vector(pose_jacobian(ch, a)[2])
    return 0.0 if n is None else abs(sum(n[j] * (a[j] - goal[j]) for j in range(N_SECTIONS)))


def angle(z: Vec3, u: Vec3) -> float:
    """Angle (rad) between the unit vectors z and u, accurate near 0 and pi."""
    cx, cy, cz = z[1] * u[2] - z[2] * u[1], z[2] * u[0] - z[0] * u[2], z[0] * u[1] - z[1] * u[0]
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), _dot(z, u))


def nearest(ch: Chain, a: Vec, t: Vec3, iters: int = 30, h: float = 1e-6) -> tuple[Vec, Vec3, float]:
    """Local minimiser of |p(a) - t| in the joint box by damped Newton (the nearest reachable point).

    Far outside the workspace Gauss-Newton (lm_position) is only linear: the residual times the
    surface's curvature is as large as J^T J. The Hessian here adds sum_k r_k d2p_k, from forward
    differences of the exact Jacobian, so it converges in a few steps; the gradient stays exact.
    """
    lim = ch.lim
    x = [min(max(v, -lo), lo) for v, lo in zip(a, lim, strict=True)]
    p, _, J, _ = pose_jacobian(ch, x)
    r = _sub(p, t)
    cost = _dot(r, r)
    mu = 1e-9
    for _ in range(iters):
        g = [_dot(J[j], r) for j in range(N_SECTIONS)]
        free = [j for j in range(N_SECTIONS) if not ((x[j] >= lim[j] and g[j] < 0) or (x[j] <= -lim[j] and g[j] > 0))]
        if not free or max(abs(g[j]) for j in free) <= 1e-12 * (1.0 + math.sqrt(cost)) * 100.0:
            break
        D: dict[int, list[Vec3]] = {}
        for j in free:
            xh = list(x)
            xh[j] += h if x[j] + h <= lim[j] else -h
            Jh = pose_jacobian(ch, xh)[2]
            s = (xh[j] - x[j])
            D[j] = [((Jh[i][0] - J[i][0]) / s, (Jh[i][1] - J[i][1]) / s, (Jh[i][2] - J[i][2]) / s) for i in free]
        H = [[_dot(J[i], J[j]) + 0.5 * (_dot(r, D[j][qi]) + _dot(r, D[i][qj])) for qj, j in enumerate(free)]
             for qi, i in enumerate(free)]  # fmt: skip
        scale = max(H[q][q] for q in range(len(free)))
        while True:
            Hm = [[H[i][j] + (mu * scale if i == j else 0.0) for j in range(len(free))] for i in range(len(free))]
            dF = _solve_small(Hm, [-g[j] for j in free])
            if dF is not None:
                break
            mu = max(mu * 100.0, 1e-6)  # indefinite (a saddle or a concave stretch): damp toward gradient descent
        d = [0.0] * N_SECTIONS
        for q, j in enumerate(free):
            d[j] = dF[q]
        d = _clamp_step(d)
        xn = [min(max(x[j] + d[j], -lim[j]), lim[j]) for j in range(N_SECTIONS)]
        pn, _, Jn, _ = pose_jacobian(ch, xn)
        rn = _sub(pn, t)
        cn = _dot(rn, rn)
        if cn <= cost:
            done = cost - cn <= 1e-15 * cost or max(abs(xn[j] - x[j]) for j in range(N_SECTIONS)) < 1e-13
            x, p, J, r, cost = xn, pn, Jn, rn, cn
            mu = max(mu * 0.1, 1e-12)
            if done:
                break
        else:
            mu *= 10.0
            if mu > 1e8:
                break
    return x, p, math.sqrt(cost)
