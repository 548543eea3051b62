"""Small array helpers for the monitor's handlers and scene."""

from __future__ import annotations

from typing import Any

import numpy as np


def pose4(flat: Any) -> np.ndarray:
    """A row-major 4x4 pose (16 numbers) as a matrix."""
    return np.asarray(flat, dtype=float).reshape(4, 4)


def is_pose(value: Any) -> bool:
    return isinstance(value, list | tuple) and len(value) == 16 and all(isinstance(v, int | float) for v in value)


def is_vec3(value: Any) -> bool:
    return isinstance(value, list | tuple) and len(value) == 3 and all(isinstance(v, int | float) for v in value)
