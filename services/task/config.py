"""Configuration of the task runner (`configs/task.toml`) and loading of its procedure file."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from services.common.bus import BusConfig
from services.common.config import load_toml

from .procedure import ProcedureConfig

WindowS = Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)]


class TaskParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    procedure: str = "configs/procedure.toml"
    ledger: str = "runs/ledger.sqlite"
    # The patient pseudonym key (32 random bytes, made on first use, 0600); relative to the project root.
    # Only the task runner reads it: the ledger keeps the patient id, everything else the ref (docs/privacy.md).
    pseudonym_key: str = ".swab/secrets/pseudonym.key"
    # Where the session recording of a run goes, written into the ledger row (the recorder writes it).
    recording: str | None = None
    # Heartbeat period on safety/heartbeat; every actuator's deadman expects one well within its deadman_s.
    heartbeat_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.02
    # The heartbeat stops when the runner's dispatcher has not completed an iteration for this long.
    stall_s: Annotated[float, msgspec.Meta(gt=0.0, le=5.0)] = 0.3
    # A stop must be acknowledged (the device's reply) within this; one retry, then the e-stop.
    stop_ack_s: Annotated[float, msgspec.Meta(gt=0.0, le=5.0)] = 0.25
    # Input stamp window. `wall`: a stamp must lie in [now - past_s, now + future_s] of this host's wall
    # clock. `sim` (replay, simulated time): the first stamp anchors the window, later ones may not lie
    # more than future_s ahead of (or past_s behind) the newest accepted one.
    clock: Literal["wall", "sim"] = "wall"
    past_s: WindowS = 30.0
    future_s: WindowS = 0.5
    # Inputs of each kind kept for the waits (services/task/world.py History): those stamped within this of
    # the message clock, and during a run every one since the run's mark, however old (the bound can never
    # drop an input a wait needs). Only memory depends on it: ~500 decoded states per 100 Hz stream at 5 s.
    history_s: Annotated[float, msgspec.Meta(gt=0.0, le=600.0)] = 5.0


class TaskConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    task: TaskParams = msgspec.field(default_factory=TaskParams)


def load_config(path: str) -> TaskConfig:
    return load_toml(path, TaskConfig)


def load_procedure(path: str) -> ProcedureConfig:
    return load_toml(path, ProcedureConfig)
