"""Configuration of the kinematics service (`configs/kinematics.toml`)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from services.common.bus import BusConfig
from services.common.config import load_toml


class KinematicsParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    robot: str = "configs/robot.toml"
    # The motors' config: every plan keeps each cable within its motor's speed, acceleration and jerk limits.
    motors: str = "configs/motors.toml"
    clock: Literal["wall", "sim"] = "wall"
    backbone_samples: Annotated[int, msgspec.Meta(ge=2, le=100)] = 8
    cable_tol_mm: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.5
    ik_pos_tol_mm: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.01
    ik_dir_tol_deg: Annotated[float, msgspec.Meta(gt=0.0, le=45.0)] = 1.0


class KinematicsConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    kinematics: KinematicsParams = msgspec.field(default_factory=KinematicsParams)


def load_config(path: str) -> KinematicsConfig:
    return load_toml(path, KinematicsConfig)
