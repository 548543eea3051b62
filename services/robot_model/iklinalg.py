"""Small dense linear algebra on plain floats for the IK loops (3-vectors, 3x3 and 4x4 solves)."""

from __future__ import annotations

import math

from services.robot_model.fastkin import Vec3
from services.robot_model.robot import N_SECTIONS

Vec = list[float]
# Longest joint step (rad) per iteration: a long linearised step would hop to another branch.
MAX_STEP_RAD = 0.3


def sub(p: Vec3, t: Vec3) -> Vec3:
    return p[0] - t[0], p[1] - t[1], p[2] - t[2]


def dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def solve3(A: list[float], b: Vec3) -> Vec3 | None:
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


def min_norm(J: list[Vec3], free: list[int], r: Vec3, mu: float, wt: Vec | None = None) -> Vec | None:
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
    y_ = solve3(A, (-r[0], -r[1], -r[2]))
    if y_ is None:
        return None
    d = [0.0] * N_SECTIONS
    for j in free:
        d[j] = dot(J[j], y_) * (1.0 if wt is None else wt[j])
    return d


def clamp_step(d: Vec) -> Vec:
    big = max(abs(v) for v in d)
    return [v * (MAX_STEP_RAD / big) for v in d] if big > MAX_STEP_RAD else d


def det3(u: Vec3, v: Vec3, w: Vec3) -> float:
    return u[0] * (v[1] * w[2] - v[2] * w[1]) - v[0] * (u[1] * w[2] - u[2] * w[1]) + w[0] * (u[1] * v[2] - u[2] * v[1])


def null_vector(J: list[Vec3]) -> Vec | None:
    """Unit n with J n = 0 for a rank-3 3x4 J (signed 3x3 minors); None when J is rank-deficient."""
    c0, c1, c2, c3 = J
    n = [det3(c1, c2, c3), -det3(c0, c2, c3), det3(c0, c1, c3), -det3(c0, c1, c2)]
    norm = math.sqrt(sum(v * v for v in n))
    scale = sum(dot(c, c) for c in J) ** 1.5
    if not norm > 1e-9 * scale:
        return None
    return [v / norm for v in n]


def solve_small(H: list[list[float]], b: Vec) -> Vec | None:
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


def angle(z: Vec3, u: Vec3) -> float:
    """Angle (rad) between the unit vectors z and u, accurate near 0 and pi."""
    cx, cy, cz = z[1] * u[2] - z[2] * u[1], z[2] * u[0] - z[0] * u[2], z[0] * u[1] - z[1] * u[0]
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), dot(z, u))
