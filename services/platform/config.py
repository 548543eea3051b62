"""Configuration of the base-stage service (`configs/platform.toml`): control loop, limits, deadman, backend."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from services.common.bus import BusConfig
from services.common.config import ConfigError, load_toml
from services.common.messages import Name

Speed = Annotated[float, msgspec.Meta(ge=0.1, le=500.0)]
Timeout = Annotated[float, msgspec.Meta(gt=0.0, le=5.0)]
StageMm = Annotated[float, msgspec.Meta(ge=-5_000.0, le=5_000.0)]
Vec3 = Annotated[list[StageMm], msgspec.Meta(min_length=3, max_length=3)]
Travel3 = Annotated[list[Annotated[float, msgspec.Meta(ge=0.0, le=2_000.0)]], msgspec.Meta(min_length=3, max_length=3)]


class SimBackendConfig(msgspec.Struct, tag="sim", tag_field="type", forbid_unknown_fields=True, kw_only=True):
    """The simulator's stage over `<prefix>/sim/stage/cmd` (the simulator holds the stations and physics)."""

    reply_timeout_s: Timeout = 0.05  # one link exchange
    max_failures: Annotated[int, msgspec.Meta(ge=1, le=100)] = 3  # failed exchanges in a row -> fault


class StationSpec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: Name
    position_mm: Vec3  # nominal position on the stage's own axes (= the robot base axes)
    travel_mm: Travel3 = msgspec.field(default_factory=lambda: [150.0, 150.0, 150.0])  # fine moves about it


class SerialBackendConfig(
    msgspec.Struct, tag="serial", tag_field="type", forbid_unknown_fields=True, kw_only=True
):
    """A 3-axis stage controller on a serial port (docs/motor-protocol.md, "Stage controller")."""

    port: Annotated[str, msgspec.Meta(min_length=1, max_length=256)]
    baud: Annotated[int, msgspec.Meta(ge=1200, le=12_000_000)] = 115_200
    reply_timeout_s: Timeout = 0.05  # as the motors: measured host jitter under load, not the line time
    max_failures: Annotated[int, msgspec.Meta(ge=1, le=100)] = 3
    # The controller's side of the deadman: it stops by itself when the host is silent this long.
    controller_watchdog_ms: Annotated[int, msgspec.Meta(ge=20, le=10_000)] = 100
    reconnect_interval_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 0.5
    transfer_speed_mm_s: Speed = 250.0  # goto
    min_mm: Vec3  # soft limits of the stage's axes
    max_mm: Vec3
    stations: Annotated[list[StationSpec], msgspec.Meta(min_length=1, max_length=20)]


BackendConfig = SimBackendConfig | SerialBackendConfig


class PlatformParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    clock: Literal["wall", "sim"] = "wall"
    rate_hz: Annotated[float, msgspec.Meta(ge=5.0, le=500.0)] = 50.0
    # At rest (no motion, the stage still, nothing changing for a moment) the cycle, and with it the
    # controller exchange, runs at `idle_rate_hz`; a command, a clear or an e-stop wakes it at once
    # (services/common/cadence.WakingTimer). base/state at rest: `idle_state_hz`, at most one per cycle.
    idle_rate_hz: Annotated[float, msgspec.Meta(ge=2.0, le=500.0)] = 10.0
    idle_state_hz: Annotated[float, msgspec.Meta(ge=1.0, le=500.0)] = 10.0
    # A moving stage stops when its commanding client's heartbeat is older than this (or its token goes).
    deadman_s: Annotated[float, msgspec.Meta(ge=0.01, le=5.0)] = 0.1
    move_speed_mm_s: Speed = 20.0  # default of a fine move
    max_move_speed_mm_s: Speed = 100.0
    max_motion_s: Annotated[float, msgspec.Meta(ge=1.0, le=3_600.0)] = 300.0  # longer moves are refused
    stop_timeout_s: Annotated[float, msgspec.Meta(ge=0.05, le=10.0)] = 1.0  # to rest after a stop, else fault
    # Servo (docs/platform.md "Servo"): a running servo stops (quick stop, reason deadman) when its newest
    # setpoint on base/servo is older than this; its speed cap and travel box may not exceed these.
    servo_timeout_s: Annotated[float, msgspec.Meta(ge=0.02, le=5.0)] = 0.1
    servo_max_speed_mm_s: Speed = 50.0
    servo_max_travel_mm: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 30.0
    # Toward a wall of its box the setpoint slows to (distance left) / servo_wall_s; at least the time the
    # stage controller moves a target on along its velocity ([sim.stage] servo_extrapolate_s + lookahead_s).
    servo_wall_s: Annotated[float, msgspec.Meta(ge=0.01, le=1.0)] = 0.15


class PlatformConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    platform: PlatformParams = msgspec.field(default_factory=PlatformParams)
    backend: BackendConfig = msgspec.field(default_factory=SimBackendConfig)


def check(cfg: PlatformConfig, path: str = "") -> None:
    p = cfg.platform
    where = f"config {path}: " if path else ""
    if not p.idle_state_hz <= p.idle_rate_hz <= p.rate_hz:
        raise ConfigError(f"{where}platform: need idle_state_hz {p.idle_state_hz} <= idle_rate_hz {p.idle_rate_hz} "
                          f"<= rate_hz {p.rate_hz}")
    if p.move_speed_mm_s > p.max_move_speed_mm_s:
        raise ConfigError(f"{where}platform.move_speed_mm_s {p.move_speed_mm_s} > max_move_speed_mm_s "
                          f"{p.max_move_speed_mm_s}")
    if p.servo_max_speed_mm_s > p.max_move_speed_mm_s:
        raise ConfigError(f"{where}platform.servo_max_speed_mm_s {p.servo_max_speed_mm_s} > max_move_speed_mm_s "
                          f"{p.max_move_speed_mm_s}")
    if p.servo_timeout_s < 2.0 / p.rate_hz:
        raise ConfigError(f"{where}platform.servo_timeout_s {p.servo_timeout_s} is under two control cycles "
                          f"({2.0 / p.rate_hz:.3f} s)")
    b = cfg.backend
    if isinstance(b, SerialBackendConfig):
        names = [s.name for s in b.stations]
        if len(set(names)) != len(names):
            raise ConfigError(f"{where}backend.stations: names must be unique, got {names}")
        if any(lo >= hi for lo, hi in zip(b.min_mm, b.max_mm, strict=True)):
            raise ConfigError(f"{where}backend.min_mm {b.min_mm} must be below max_mm {b.max_mm} on every axis")
        for s in b.stations:
            if any(not lo <= v <= hi for v, lo, hi in zip(s.position_mm, b.min_mm, b.max_mm, strict=True)):
                raise ConfigError(f"{where}station {s.name!r} at {s.position_mm} mm is outside the soft limits "
                                  f"{b.min_mm}..{b.max_mm} mm")


def load_config(path: str) -> PlatformConfig:
    cfg = load_toml(path, PlatformConfig)
    check(cfg, path)
    return cfg
