"""Configuration of the world simulator (`configs/sim.toml`)."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from services.common.bus import BusConfig
from services.common.config import load_toml

from .loadcell import LoadCellParams
from .patient import PatientParams
from .stage import StageParams
from .truth import ModelError


class SimParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    robot: str = "configs/robot.toml"
    station: str = "configs/station.toml"
    clock: Literal["wall", "sim"] = "wall"
    rate_hz: Annotated[float, msgspec.Meta(ge=10.0, le=2_000.0)] = 100.0  # physics steps
    publish_hz: Annotated[float, msgspec.Meta(gt=0.0, le=500.0)] = 50.0  # sim/world
    # A world whose truth has not changed for rest_after_s (nothing moves, nothing touches) is published at
    # rest_publish_hz instead: the tool head's simulated readings keep fresh stamps within its timeouts.
    rest_publish_hz: Annotated[float, msgspec.Meta(ge=2.5, le=500.0)] = 10.0
    rest_after_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 1.0
    start_station: str = "home"
    # Fault injection for tests and demos: this many grasps fail to seal before one holds.
    seal_failures: Annotated[int, msgspec.Meta(ge=0, le=1000)] = 0
    model_error: ModelError = msgspec.field(default_factory=ModelError)
    stage: StageParams = msgspec.field(default_factory=StageParams)
    # The moving patient and the compliant wall (docs/sim.md); off by default: a still patient, the spring wall.
    patient: PatientParams = msgspec.field(default_factory=PatientParams)
    force_sensor: LoadCellParams = msgspec.field(default_factory=LoadCellParams)


class SimConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    sim: SimParams = msgspec.field(default_factory=SimParams)


def load_config(path: str) -> SimConfig:
    return load_toml(path, SimConfig)
