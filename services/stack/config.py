"""Configuration of `swab up` (`configs/stack.toml`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec

from services.common.bus import BusConfig
from services.common.config import ConfigError, load_toml
from services.common.messages import Name

Backend = Literal["sim", "real"]


class StackService(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: Name
    # The backends this service runs under: the world simulator only runs with `sim`.
    backends: list[Backend] = msgspec.field(default_factory=lambda: ["sim", "real"])


class StackParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    router_endpoint: str = "tcp/127.0.0.1:7447"
    router_config: str = "configs/zenoh/router.json5"
    start_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=600.0)] = 30.0
    stop_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=120.0)] = 10.0
    services: list[StackService] = msgspec.field(default_factory=list)


class StackConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    stack: StackParams = msgspec.field(default_factory=StackParams)


def load_stack(config_dir: str | Path) -> StackConfig:
    d = Path(config_dir)
    cfg = load_toml(d / "stack.toml", StackConfig)
    names = [s.name for s in cfg.stack.services]
    if len(set(names)) != len(names):
        raise ConfigError(f"{d / 'stack.toml'}: a service is listed twice: {names}")
    return cfg


def service_config_path(config_dir: str | Path, name: str, backend: Backend) -> Path:
    d = Path(config_dir)
    real = d / "real" / f"{name}.toml"
    if backend == "real" and real.is_file():
        return real
    return d / f"{name}.toml"
