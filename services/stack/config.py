"""Configuration of `swab up` (`configs/stack.toml`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec

from services.common.bus import BusConfig
from services.common.config import ConfigError, load_toml
from services.common.messages import Name

Backend = Literal["sim", "real"]
# `embedded`: `swab up` runs the router in its own process; `external`: it connects to a router run elsewhere
# (`python -m services.stack.router`, zenohd), which outlives the stack and may die on its own.
RouterMode = Literal["embedded", "external"]
PositiveS = Annotated[float, msgspec.Meta(gt=0.0, le=600.0)]


class StackService(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: Name
    # The backends this service runs under: the world simulator only runs with `sim`.
    backends: list[Backend] = msgspec.field(default_factory=lambda: ["sim", "real"])


class StackParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    router: RouterMode = "embedded"
    router_endpoint: str = "tls/127.0.0.1:7447"
    router_config: str = "configs/zenoh/router.json5"
    start_timeout_s: PositiveS = 30.0
    # The SIGTERM grace of each service, from its own SIGTERM (services/common/launch.py STOP_GRACE_S).
    stop_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=120.0)] = 20.0
    # Supervision: a service that dies is restarted after restart_initial_s, doubling up to restart_max_s;
    # more than restart_limit restarts within restart_window_s stops the stack (0: never restart).
    restart_initial_s: PositiveS = 0.5
    restart_max_s: PositiveS = 8.0
    restart_limit: Annotated[int, msgspec.Meta(ge=0, le=1000)] = 5
    restart_window_s: PositiveS = 60.0
    # How many lines of a dead service's log the stack shows.
    log_tail_lines: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 15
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
    if cfg.stack.restart_max_s < cfg.stack.restart_initial_s:
        raise ConfigError(f"{d / 'stack.toml'}: stack.restart_max_s ({cfg.stack.restart_max_s}) is below "
                          f"stack.restart_initial_s ({cfg.stack.restart_initial_s})")
    return cfg


def service_config_path(config_dir: str | Path, name: str, backend: Backend) -> Path:
    d = Path(config_dir)
    real = d / "real" / f"{name}.toml"
    if backend == "real" and real.is_file():
        return real
    return d / f"{name}.toml"
