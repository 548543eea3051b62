"""Constant-curvature forward kinematics, cable lengths, cable->angle closed form and Jacobians."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model.robot import N_CABLES, N_SECTIONS, FloatArray, RobotModel

# Angles a hair beyond the limit are accepted so that optimiser results sitting on a bound pass.
LIMIT_TOL_RAD = 1e-9
# Below this |alpha| the derivative formulas cancel catastrophically; a Taylor series is exact there.
_SERIES_BELOW = 1e-2


class CableLengthError(ValueError):
    """Cable lengths that no configuration of the robot produces."""


@dataclass(frozen=True)
class CableFkResult:
    alpha: FloatArray  # (4,) rad
    residual_mm: FloatArray  # (4,) sum-of-pair consistency residual per section


# ---------------------------------------------------------------- input validation
def check_alpha(model: RobotModel, alpha: npt.ArrayLike, name: str = "alpha") -> FloatArray:
    """(4,) finite angles within the section limits, else ValueError naming section, value, limit."""
    a = np.asarray(alpha, dtype=np.float64)
    if a.shape != (N_SECTIONS,):
        raise ValueError(f"{name} must have shape ({N_SECTIONS},), got {a.shape}")
    _check_rows(model, a[None, :], name)
    return a


def check_alpha_batch(model: RobotModel, alpha: npt.ArrayLike, name: str = "alpha") -> FloatArray:
    a = np.asarray(alpha, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != N_SECTIONS:
        raise ValueError(f"{name} must have shape (N, {N_SECTIONS}), got {a.shape}")
    _check_rows(model, a, name)
    return a


def _check_rows(model: RobotModel, a: FloatArray, name: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        where = f"row {row} " if a.shape[0] > 1 else ""
        raise ValueError(f"{name} {where}section {model.section_names[col]} is not finite: {a[row, col]}")
    over = np.abs(a) > model.limit + LIMIT_TOL_RAD
    if over.any():
        row, col = np.argwhere(over)[0]
        where = f"row {row} " if a.shape[0] > 1 else ""
        raise ValueError(
            f"{name} {where}section {model.section_names[col]} = {np.degrees(a[row, col]):.4f} deg "
            f"is beyond the limit +/-{np.degrees(model.limit[col]):.4f} deg"
        )


# ---------------------------------------------------------------- stable arc functions
def g1(a: FloatArray) -> FloatArray:
    """(1 - cos a)/a without the 0/0 at a = 0."""
    h = np.sinc(a / (2.0 * np.pi))  # sin(a/2)/(a/2)
    return np.asarray(0.5 * a * h * h)


def g2(a: FloatArray) -> FloatArray:
    """sin(a)/a without the 0/0 at a = 0."""
    return np.asarray(np.sinc(a / np.pi))


def dg1(a: FloatArray) -> FloatArray:
    a = np.asarray(a, dtype=np.float64)
    small = np.abs(a) < _SERIES_BELOW
    safe = np.where(small, 1.0, a)
    direct = (safe * np.sin(safe) - (1.0 - np.cos(safe))) / (safe * safe)
    a2 = a * a
    series = 0.5 - a2 / 8.0 + a2 * a2 / 144.0 - a2 * a2 * a2 / 5760.0
    return np.where(small, series, direct)


def dg2(a: FloatArray) -> FloatArray:
    a = np.asarray(a, dtype=np.float64)
    small = np.abs(a) < _SERIES_BELOW
    safe = np.where(small, 1.0, a)
    direct = (safe * np.cos(safe) - np.sin(safe)) / (safe * safe)
    a2 = a * a
    series = a * (-1.0 / 3.0 + a2 / 30.0 - a2 * a2 / 840.0 + a2 * a2 * a2 / 45360.0)
    return np.where(small, series, direct)


# ---------------------------------------------------------------- section transforms
def _section_transforms(
    model: RobotModel, alpha: FloatArray, derivative: bool = False
) -> tuple[FloatArray, FloatArray | None]:
    """Local transforms T_i (N,4,4,4) = Rz(theta) A(alpha) Rz(-theta), optionally dT_i/dalpha_i."""
    n = alpha.shape[0]
    S, d = model.S[None, :], model.d[None, :]
    c, s = np.cos(alpha), np.sin(alpha)
    ct, st = np.cos(model.theta)[None, :], np.sin(model.theta)[None, :]
    # A's position in the bending plane: arc end plus the connector along the bent tangent.
    u = S * g1(alpha) + d * s  # along the bending direction
    w = S * g2(alpha) + d * c  # along the base z axis
    T = np.zeros((n, N_SECTIONS, 4, 4))
    _fill(T, c, s, ct, st, u, w, one=1.0)
    if not derivative:
        return T, None
    du = S * dg1(alpha) + d * c
    dw = S * dg2(alpha) + -d * s
    dT = np.zeros((n, N_SECTIONS, 4, 4))
    # d/da of (c, s) is (-s, c); the constant part of the rotation differentiates to zero.
    _fill(dT, -s, c, ct, st, du, dw, one=0.0)
    return T, dT


def _fill(
    M: FloatArray,
    c: FloatArray,
    s: FloatArray,
    ct: FloatArray,
    st: FloatArray,
    u: FloatArray,
    w: FloatArray,
    one: float,
) -> None:
    # Rz(t) Ry(a) Rz(-t) written out; `one` is 1 for the matrix and 0 for its derivative
    # (the identity-like terms do not depend on alpha).
    M[..., 0, 0] = ct * ct * c + st * st * one
    M[..., 0, 1] = ct * st * (c - one)
    M[..., 0, 2] = ct * s
    M[..., 1, 0] = ct * st * (c - one)
    M[..., 1, 1] = st * st * c + ct * ct * one
    M[..., 1, 2] = st * s
    M[..., 2, 0] = -ct * s
    M[..., 2, 1] = -st * s
    M[..., 2, 2] = c
    M[..., 0, 3] = ct * u
    M[..., 1, 3] = st * u
    M[..., 2, 3] = w
    M[..., 3, 3] = one


def _tool_offset(model: RobotModel, swab_held: bool) -> FloatArray:
    t = np.eye(4)
    t[2, 3] = model.cup_mm + (model.swab_mm if swab_held else 0.0)
    return t


# ---------------------------------------------------------------- forward kinematics
def section_frames(model: RobotModel, alpha: npt.ArrayLike) -> list[FloatArray]:
    """Base-frame pose of each section end (top of its upper connector), base -> tip."""
    a = check_alpha(model, alpha)
    T, _ = _section_transforms(model, a[None, :])
    frames, acc = [], np.eye(4)
    for i in range(N_SECTIONS):
        acc = acc @ T[0, i]
        frames.append(acc.copy())
    return frames


def fk(model: RobotModel, alpha: npt.ArrayLike) -> FloatArray:
    """Tip pose (4x4, top of section 4's connector) in the base frame (top of the base disc)."""
    return section_frames(model, alpha)[-1]


def tool_pose(model: RobotModel, alpha: npt.ArrayLike, swab_held: bool = False) -> FloatArray:
    """Tool point pose: tip translated along its z axis by the cup (plus the swab when held)."""
    return fk(model, alpha) @ _tool_offset(model, swab_held)


def camera_pose(model: RobotModel, alpha: npt.ArrayLike) -> FloatArray:
    return fk(model, alpha) @ model.camera


def fk_batch(model: RobotModel, alpha: npt.ArrayLike, swab_held: bool | None = None) -> FloatArray:
    """(N,4,4) tip poses, or tool poses when swab_held is a bool."""
    a = check_alpha_batch(model, alpha)
    T, _ = _section_transforms(model, a)
    acc = T[:, 0]
    for i in range(1, N_SECTIONS):
        acc = acc @ T[:, i]
    if swab_held is not None:
        acc = acc @ _tool_offset(model, swab_held)
    return np.asarray(acc)


def fk_positions(model: RobotModel, alpha: npt.ArrayLike, swab_held: bool | None = None) -> FloatArray:
    """(N,3) tip positions (or tool points when swab_held is given) for a batch of configurations."""
    return fk_batch(model, alpha, swab_held)[:, :3, 3]


def backbone(
    model: RobotModel, alpha: npt.ArrayLike, samples_per_section: int = 10
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Backbone polyline (N,3) base -> tip and the indices of base and each connector top."""
    if not isinstance(samples_per_section, int) or not 1 <= samples_per_section <= 1000:
        raise ValueError(f"samples_per_section must be an int in 1..1000, got {samples_per_section!r}")
    a = check_alpha(model, alpha)
    T, _ = _section_transforms(model, a[None, :])
    t = np.arange(1, samples_per_section + 1) / samples_per_section
    pts: list[FloatArray] = [np.zeros((1, 3))]
    bounds = [0]
    acc = np.eye(4)
    for i in range(N_SECTIONS):
        phi = t * a[i]
        u, w = t * model.S[i] * g1(phi), t * model.S[i] * g2(phi)
        ct, st = np.cos(model.theta[i]), np.sin(model.theta[i])
        local = np.stack([ct * u, st * u, w, np.ones_like(u)], axis=1)
        pts.append((local @ acc.T)[:, :3])
        acc = acc @ T[0, i]
        pts.append(acc[None, :3, 3])
        bounds.append(sum(len(p) for p in pts) - 1)
    return np.concatenate(pts), np.array(bounds, dtype=np.int64)


# ---------------------------------------------------------------- Jacobians
def jacobian(
    model: RobotModel, alpha: npt.ArrayLike, *, tool: bool = False, swab_held: bool = False
) -> tuple[FloatArray, FloatArray]:
    """d(position)/d(alpha) (3,4) mm/rad and d(z axis)/d(alpha) (3,4) 1/rad of the tip or tool point."""
    a = check_alpha(model, alpha)
    T, dT = _section_transforms(model, a[None, :], derivative=True)
    assert dT is not None
    prefix = [np.eye(4)]
    for i in range(N_SECTIONS - 1):
        prefix.append(prefix[-1] @ T[0, i])
    suffix = [_tool_offset(model, swab_held) if tool else np.eye(4)]
    for i in range(N_SECTIONS - 1, 0, -1):
        suffix.insert(0, T[0, i] @ suffix[0])
    Jp, Jz = np.zeros((3, N_SECTIONS)), np.zeros((3, N_SECTIONS))
    for i in range(N_SECTIONS):
        D = prefix[i] @ dT[0, i] @ suffix[i]
        Jp[:, i], Jz[:, i] = D[:3, 3], D[:3, 2]
    return Jp, Jz


# ---------------------------------------------------------------- cables
def cable_contributions(model: RobotModel, alpha: npt.ArrayLike) -> FloatArray:
    """(8,4) length of each cable inside each section: chord between connector holes + connector."""
    a = check_alpha(model, alpha)
    return _contrib(model, a[None, :])[0]


def _contrib(model: RobotModel, a: FloatArray) -> FloatArray:
    # 2*(S/a - lever)*sin(a/2) + d, with 2*(S/a)*sin(a/2) = S*sinc(a/2) to survive a = 0.
    arc = model.S * np.sinc(a / (2.0 * np.pi))  # (N,4)
    sh = 2.0 * np.sin(a / 2.0)
    c = arc[:, None, :] - model.lever[None, :, :] * sh[:, None, :] + model.d
    return np.where(model.mask[None], c, 0.0)


def cable_lengths(model: RobotModel, alpha: npt.ArrayLike) -> FloatArray:
    """(8,) cable path lengths (mm) from the base disc top to each cable's anchor connector."""
    return cable_contributions(model, alpha).sum(axis=1)


def cable_lengths_batch(model: RobotModel, alpha: npt.ArrayLike) -> FloatArray:
    a = check_alpha_batch(model, alpha)
    return _contrib(model, a).sum(axis=2)


def cable_jacobian(model: RobotModel, alpha: npt.ArrayLike) -> FloatArray:
    """(8,4) d(cable length)/d(alpha) in mm/rad."""
    a = check_alpha(model, alpha)
    darc = model.S * 0.5 * dg2(a / 2.0)
    J = darc[None, :] - model.lever * np.cos(a / 2.0)[None, :]
    return np.where(model.mask, J, 0.0)


def cable_fk(model: RobotModel, lengths: npt.ArrayLike, tol_mm: float = 0.5) -> CableFkResult:
    """Exact closed-form angles from the 8 cable lengths, base section first.

    The lengths of section j's own cables, minus what sections below it use, differ by
    2*(lever_b - lever_a)*sin(alpha_j/2): that fixes alpha_j. Their sum is then a free check.
    """
    L = np.asarray(lengths, dtype=np.float64)
    if L.shape != (N_CABLES,):
        raise ValueError(f"cable lengths must have shape ({N_CABLES},), got {L.shape}")
    if not np.isfinite(L).all():
        k = int(np.argmin(np.isfinite(L)))
        raise ValueError(f"cable length {model.cable_names[k]} is not finite: {L[k]}")
    if not (np.isfinite(tol_mm) and tol_mm > 0):
        raise ValueError(f"tol_mm must be positive and finite, got {tol_mm}")
    alpha = np.zeros(N_SECTIONS)
    residual = np.zeros(N_SECTIONS)
    for j in range(N_SECTIONS):
        ia, ib = model.pairs[j]
        ca, cb = model.cable_names[ia], model.cable_names[ib]
        below = _contrib(model, alpha[None, :])[0][:, :j].sum(axis=1)
        ra, rb = L[ia] - below[ia], L[ib] - below[ib]
        sin_half = (ra - rb) / (2.0 * (model.lever[ib, j] - model.lever[ia, j]))
        head = f"cable lengths no configuration produces: section {model.section_names[j]} ({ca}, {cb})"
        if abs(sin_half) > 1.0:
            raise CableLengthError(f"{head} needs sin(alpha/2) = {sin_half:.4f}, beyond +/-1")
        aj = 2.0 * float(np.arcsin(sin_half))
        if abs(aj) > model.limit[j] + LIMIT_TOL_RAD:
            raise CableLengthError(
                f"{head} bend {np.degrees(aj):.3f} deg beyond the limit +/-{np.degrees(model.limit[j]):.3f} deg"
            )
        alpha[j] = aj
        own = _contrib(model, alpha[None, :])[0][:, j]
        residual[j] = (ra + rb) - (own[ia] + own[ib])
        if abs(residual[j]) > tol_mm:
            raise CableLengthError(f"{head} residual {residual[j]:.3f} mm (tolerance {tol_mm} mm)")
    return CableFkResult(alpha=alpha, residual_mm=residual)
