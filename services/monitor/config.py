"""Configuration of the monitor service (`configs/monitor.toml`)."""

from __future__ import annotations

from typing import Annotated

import msgspec

from services.common.bus import BusConfig
from services.common.config import load_toml

Port = Annotated[int, msgspec.Meta(ge=0, le=65535)]


class MonitorParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    application_id: str = "cruciswab"
    # Empty: a fresh id per run. `make demo` passes the run id so the .rrd and the ledger row match.
    recording_id: str = ""
    # Sinks. Viewers always connect to the monitor (file or gRPC server): the monitor never connects out
    # to a viewer, so an absent viewer can never stall it (see docs/ARCHITECTURE.md "Monitoring").
    save: str = ""  # write an .rrd here ("" = no file)
    serve: bool = False  # host a gRPC server (and the web viewer) for remote viewers
    spawn: bool = False  # start a local native viewer connected to the monitor's gRPC server
    bind: str = "127.0.0.1"  # interface of the gRPC server and the web viewer
    grpc_port: Port = 9876
    web_port: Port = 9090
    web_viewer: bool = True  # with `serve`: also host the web viewer over HTTP
    server_memory_limit: str = "512MiB"  # the gRPC server drops the oldest data beyond this
    viewer_executable: str = ""  # "" = the `rerun` that ships with rerun-sdk
    # Inputs.
    station: str = "configs/station.toml"  # static scene; a missing file only skips the station
    robot: str = "configs/robot.toml"
    # Camera frames wait in their own queue that drops the oldest, so video never delays anything else.
    camera_queue: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 4
    camera_max_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 15.0
    # Periodic state streams are logged at most this often (by source stamp; 0 = every sample).
    max_rate_hz: Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)] = 100.0
    # Bounded backlog: a monitor that falls behind drops new samples (counted) instead of lagging further.
    inbox_size: Annotated[int, msgspec.Meta(ge=10, le=1_000_000)] = 2000
    drain_timeout_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 2.0
    stats_period_s: Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)] = 10.0
    flush_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 3.0


class MonitorConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    monitor: MonitorParams = msgspec.field(default_factory=MonitorParams)


def load_config(path: str) -> MonitorConfig:
    return load_toml(path, MonitorConfig)
