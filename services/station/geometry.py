"""Rigid transforms (4x4, mm) used by the station, the world physics and the renderer."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def rot_z(yaw_rad: float) -> FloatArray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: npt.ArrayLike, angle_rad: float) -> FloatArray:
    """Rodrigues rotation about `axis` (any length > 0)."""
    a = np.asarray(axis, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if n < 1e-12 or angle_rad == 0.0:
        return np.eye(3)
    a = a / n
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def rot_rpy(rpy_rad: Sequence[float]) -> FloatArray:
    """Rz(yaw) Ry(pitch) Rx(roll), the same convention as the robot description's camera rpy."""
    r, p, y = rpy_rad
    return rot_z(y) @ rot_axis([0, 1, 0], p) @ rot_axis([1, 0, 0], r)


def frame_from_normal_up(normal: npt.ArrayLike, up: npt.ArrayLike) -> FloatArray:
    """Rotation whose z axis is `normal` and whose y axis is `up` made orthogonal to it."""
    z = np.asarray(normal, dtype=np.float64)
    z = z / np.linalg.norm(z)
    u = np.asarray(up, dtype=np.float64)
    y = u - (u @ z) * z
    ny = float(np.linalg.norm(y))
    if ny < 1e-9:
        raise ValueError(f"up {list(u)} is parallel to normal {list(z)}")
    y = y / ny
    return np.column_stack([np.cross(y, z), y, z])


def transform(R: npt.ArrayLike, t: npt.ArrayLike) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv(T: FloatArray) -> FloatArray:
    """Inverse of a rigid transform without a general matrix inverse."""
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def apply(T: FloatArray, p: npt.ArrayLike) -> FloatArray:
    return np.asarray(T[:3, :3] @ np.asarray(p, dtype=np.float64) + T[:3, 3])


def flat(T: FloatArray) -> list[float]:
    """Row-major 16 floats, the wire format of `Pose`."""
    return [float(v) for v in np.asarray(T).reshape(-1)]


def unflat(v: Sequence[float]) -> FloatArray:
    return np.asarray(v, dtype=np.float64).reshape(4, 4)


def angle_between(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Angle (rad) between two vectors, robust near 0 and pi."""
    u, v = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(math.atan2(float(np.linalg.norm(np.cross(u, v))), float(u @ v)))
