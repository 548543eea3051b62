"""Scalar closed-form tool pose and Jacobian for the IK inner loop (numpy's per-call cost dominates at 4x4)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.robot_model.robot import N_SECTIONS, FloatArray, RobotModel

# Below this |alpha| the arc functions' closed forms cancel catastrophically; Taylor series are exact there.
_SERIES_BELOW = 1e-2

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


@dataclass(frozen=True)
class Chain:
    """The constants of one model and tool length, as plain floats."""

    S: tuple[float, ...]
    d: tuple[float, ...]
    ct: tuple[float, ...]
    st: tuple[float, ...]
    lim: tuple[float, ...]
    tool_mm: float  # tool point beyond the tip along its z axis


def chain(model: RobotModel, swab_held: bool) -> Chain:
    tool = model.cup_mm + (model.swab_mm if swab_held else 0.0)
    return Chain(
        tuple(float(v) for v in model.S), tuple(float(v) for v in model.d),
        tuple(math.cos(float(t)) for t in model.theta), tuple(math.sin(float(t)) for t in model.theta),
        tuple(float(v) for v in model.limit), float(tool),
    )  # fmt: skip


def _arc(a: float) -> tuple[float, float, float, float]:
    """g1 = (1 - cos a)/a, g2 = sin(a)/a and their derivatives."""
    if abs(a) < _SERIES_BELOW:
        a2 = a * a
        g1 = a * (0.5 - a2 / 24.0 + a2 * a2 / 720.0)
        g2 = 1.0 - a2 / 6.0 + a2 * a2 / 120.0 - a2 * a2 * a2 / 5040.0
        dg1 = 0.5 - a2 / 8.0 + a2 * a2 / 144.0 - a2 * a2 * a2 / 5760.0
        dg2 = a * (-1.0 / 3.0 + a2 / 30.0 - a2 * a2 / 840.0 + a2 * a2 * a2 / 45360.0)
        return g1, g2, dg1, dg2
    c, s = math.cos(a), math.sin(a)
    return (1.0 - c) / a, s / a, (a * s - (1.0 - c)) / (a * a), (a * c - s) / (a * a)


def pose_jacobian(ch: Chain, a: list[float] | tuple[float, ...]) -> tuple[Vec3, Vec3, list[Vec3], list[Vec3]]:
    """Tool point p, tool z axis z, and the columns dp/da_i, dz/da_i (same as model.tool_pose / jacobian).

    One backward sweep: section i's transform is a rotation by alpha_i about k_i = (-sin t, cos t, 0) plus
    the arc's end t_i, so in its base frame dp/da_i = k_i x (p - t_i) + dt_i/da_i and dz/da_i = k_i x z;
    every column found so far is then carried into the frame below by the same cheap rotation.
    """
    px, py, pz = 0.0, 0.0, ch.tool_mm
    zx, zy, zz = 0.0, 0.0, 1.0
    jp: list[list[float]] = []
    jz: list[list[float]] = []
    for i in range(N_SECTIONS - 1, -1, -1):
        ai, ct, st, S, d = a[i], ch.ct[i], ch.st[i], ch.S[i], ch.d[i]
        c, s = math.cos(ai), math.sin(ai)
        g1, g2, dg1, dg2 = _arc(ai)
        u, w = S * g1 + d * s, S * g2 + d * c
        du, dw = S * dg1 + d * c, S * dg2 - d * s
        # Carry the tool point, the z axis and the columns of the sections above into this base frame.
        for v in (*jp, *jz):
            h = ct * v[0] + st * v[1]
            dh = c * h + s * v[2] - h
            v[0], v[1], v[2] = v[0] + ct * dh, v[1] + st * dh, -s * h + c * v[2]
        h = ct * px + st * py
        dh = c * h + s * pz - h
        rx, ry, rz = px + ct * dh, py + st * dh, -s * h + c * pz  # R_i p: p - t_i in this frame
        h = ct * zx + st * zy
        dh = c * h + s * zz - h
        zx, zy, zz = zx + ct * dh, zy + st * dh, -s * h + c * zz
        # k x v = (ct vz, st vz, -(ct vx + st vy)).
        jp.append([ct * rz + ct * du, st * rz + st * du, -(ct * rx + st * ry) + dw])
        jz.append([ct * zz, st * zz, -(ct * zx + st * zy)])
        px, py, pz = rx + ct * u, ry + st * u, rz + w
    jp.reverse()
    jz.reverse()
    return (px, py, pz), (zx, zy, zz), [(v[0], v[1], v[2]) for v in jp], [(v[0], v[1], v[2]) for v in jz]


def position(ch: Chain, a: list[float] | tuple[float, ...]) -> Vec3:
    """Tool point only (no derivatives)."""
    x, y, z = 0.0, 0.0, ch.tool_mm
    for i in range(N_SECTIONS - 1, -1, -1):
        ai, ct, st, S, d = a[i], ch.ct[i], ch.st[i], ch.S[i], ch.d[i]
        c, s = math.cos(ai), math.sin(ai)
        g1, g2, _, _ = _arc(ai)
        u, w = S * g1 + d * s, S * g2 + d * c
        # Rotate (x, y, z) about the section's bending axis: in-plane component h = ct x + st y.
        h = ct * x + st * y
        hn = c * h + s * z
        zn = -s * h + c * z
        x, y, z = x + ct * (hn - h) + ct * u, y + st * (hn - h) + st * u, zn + w
    return x, y, z


def positions_axes(ch: Chain, alpha: npt.NDArray[np.float64]) -> tuple[FloatArray, FloatArray]:
    """(N,3) tool points and (N,3) tool z axes for (N,4) angles: position()'s sweep on whole columns."""
    n = alpha.shape[0]
    P = np.zeros((n, 3))
    P[:, 2] = ch.tool_mm
    Z = np.zeros((n, 3))
    Z[:, 2] = 1.0
    for i in range(N_SECTIONS - 1, -1, -1):
        ai, ct, st, S, d = alpha[:, i], ch.ct[i], ch.st[i], ch.S[i], ch.d[i]
        c, s = np.cos(ai), np.sin(ai)
        h2 = np.sinc(ai / (2.0 * np.pi))  # sin(a/2)/(a/2): g1 = a h2^2 / 2, g2 = sinc(a)
        u = S * 0.5 * ai * h2 * h2 + d * s
        w = S * np.sinc(ai / np.pi) + d * c
        for V, t in ((P, True), (Z, False)):
            h = ct * V[:, 0] + st * V[:, 1]
            dh = c * h + s * V[:, 2] - h
            V[:, 2] = -s * h + c * V[:, 2] + (w if t else 0.0)
            V[:, 0] += ct * (dh + (u if t else 0.0))
            V[:, 1] += st * (dh + (u if t else 0.0))
    return P, Z
