"""Configuration of the task runner (`configs/task.toml`) and loading of its procedure file."""

from __future__ import annotations

from typing import Annotated

import msgspec

from services.common.bus import BusConfig
from services.common.config import load_toml

from .procedure import ProcedureConfig


class TaskParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    procedure: str = "configs/procedure.toml"
    ledger: str = "runs/ledger.sqlite"
    # Where the session recording of a run goes, written into the ledger row (the recorder writes it).
    recording: str | None = None
    heartbeat_s: Annotated[float, msgspec.Meta(gt=0.0, le=5.0)] = 0.2


class TaskConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    task: TaskParams = msgspec.field(default_factory=TaskParams)


def load_config(path: str) -> TaskConfig:
    return load_toml(path, TaskConfig)


def load_procedure(path: str) -> ProcedureConfig:
    return load_toml(path, ProcedureConfig)
