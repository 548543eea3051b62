"""Configuration of the monitor service (`configs/monitor.toml`)."""

from __future__ import annotations

import json
from typing import Annotated

import msgspec

from services.common.bus import BusConfig
from services.common.config import load_toml

Port = Annotated[int, msgspec.Meta(ge=0, le=65535)]
BodyMm = Annotated[float, msgspec.Meta(gt=0.0, le=500.0)]
SheetMm = Annotated[float, msgspec.Meta(gt=0.0, le=10.0)]


class BodyParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """How the robot is drawn: the parts configs/robot.toml does not describe (kinematics needs none of them)."""

    # Paper sec. 2: 0.3 mm spring-steel sheets, 0.2 mm for the tip section (base -> tip).
    sheet_thickness_mm: Annotated[list[SheetMm], msgspec.Meta(min_length=4, max_length=4)] = msgspec.field(
        default_factory=lambda: [0.3, 0.3, 0.3, 0.2])
    # The paper gives no sheet width: a nominal value until the prototype is measured.
    sheet_width_mm: BodyMm = 20.0
    connector_radius_mm: BodyMm = 21.0  # paper sec. 2: "a radius of 21 mm"
    segments_per_section: Annotated[int, msgspec.Meta(ge=1, le=64)] = 8
    body_max_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 15.0  # the tip frames keep the full rate
    body_rest_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 0.5  # a body at rest (same angles)
    # The cup and the swab, as configs/station.toml [cup] radius_mm and [swab] (lengths come from robot.toml).
    cup_radius_mm: BodyMm = 5.0
    swab_shaft_diameter_mm: BodyMm = 2.5
    swab_head_diameter_mm: BodyMm = 5.0
    swab_head_length_mm: BodyMm = 20.0


# The periodic state streams: the only ones the monitor thins (events, task and tool status never are).
# Detections come as their viewers' copy, tool/detections/view, already at [vision] view_hz at the source:
# the full-rate tool/detections (the task runner's) is not subscribed at all.
THINNABLE = frozenset({"motors/state", "kinematics/state", "sim/world", "base/state", "tool/force",
                       "tool/suction/state", "tool/detections/view"})
# Their default ceilings (Hz): what a person watching can follow (the sources run at 30-100 Hz). Each logged
# sample costs the monitor 1-8 ms of rerun encoding, so these set its CPU; the recorder keeps every sample.
DEFAULT_RATES = {"motors/state": 5.0, "kinematics/state": 20.0, "sim/world": 5.0, "base/state": 5.0,
                 "tool/force": 10.0, "tool/suction/state": 5.0}
RateHz = Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)]
# Readings that carry sensor noise are never equal from sample to sample, so they would never be "at rest":
# per stream and field, a change up to this much from the value last logged still counts as rest (about
# 5 sigma of the sensors' noise, configs/vision.toml noise_n 0.01 N and noise_kpa 0.1 kPa; the task's
# force and seal thresholds are 10-100 times larger). Any larger change is logged at once.
DEFAULT_REST_TOLERANCE = {"tool/force": {"force_n": 0.05}, "tool/suction/state": {"pressure_kpa": 0.5}}
Tolerance = Annotated[float, msgspec.Meta(ge=0.0, le=1_000.0)]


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
    # Not 9876: that is the viewer's own default port, and a viewer finding it taken hands its URL to
    # whatever listens there instead of opening (the README's `rerun rerun+http://127.0.0.1:9877/proxy`).
    grpc_port: Port = 9877
    web_port: Port = 9090
    web_viewer: bool = True  # with `serve`: also host the web viewer over HTTP
    server_memory_limit: str = "64MiB"  # the gRPC server drops the oldest data beyond this (its memory)
    viewer_executable: str = ""  # "" = the `rerun` that ships with rerun-sdk
    # Inputs.
    station: str = "configs/station.toml"  # static scene; a missing file only skips the station
    robot: str = "configs/robot.toml"
    vision: str = "configs/vision.toml"  # camera intrinsics and marker sizes (camera view); missing: 3D only
    body: BodyParams = msgspec.field(default_factory=BodyParams)
    # Camera frames wait in their own queue that drops the oldest, so video never delays anything else.
    camera_queue: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 4
    camera_max_hz: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 10.0
    # Periodic state streams are logged at most this often (by source stamp; 0 = every sample).
    max_rate_hz: Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)] = 100.0
    # A state stream at rest (the sample equal to the last one logged but for its stamps and counters) is
    # logged at most this often (0 = every sample); any change is logged at once.
    rest_hz: Annotated[float, msgspec.Meta(ge=0.0, le=10_000.0)] = 1.0
    # Per stream (THINNABLE keys) and numeric field: a change this small from the value last logged is still
    # rest (sensor noise). {} = exact equality only.
    rest_tolerance: dict[str, dict[str, Tolerance]] = msgspec.field(
        default_factory=lambda: {k: dict(v) for k, v in DEFAULT_REST_TOLERANCE.items()})
    # Per-stream ceilings (key suffix -> Hz), applied by Zenoh on the monitor's own session (downsampling on
    # ingress, by receive time) before a sample reaches Python: a thinned sample costs no callback, no copy
    # and no decode. Only THINNABLE keys; {} = none (every sample reaches the stamp check above).
    rates: dict[str, RateHz] = msgspec.field(default_factory=lambda: dict(DEFAULT_RATES))
    # Zenoh shared memory on the monitor's own session. Off: the router copies what it forwards into the
    # socket instead, so the monitor maps none of the publishers' 16 MiB pools (each one's touched pages
    # counted in its memory); it consumes a few MB/s, where the copy costs nothing that shows.
    shared_memory: bool = False
    # Bounded backlog: a monitor that falls behind drops new samples (counted) instead of lagging further.
    inbox_size: Annotated[int, msgspec.Meta(ge=10, le=1_000_000)] = 2000
    drain_timeout_s: Annotated[float, msgspec.Meta(ge=0.0, le=60.0)] = 2.0
    stats_period_s: Annotated[float, msgspec.Meta(gt=0.0, le=3600.0)] = 10.0
    flush_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 3.0
    # Rerun's chunk batcher: rows are sent in chunks at most this often (the live view lags by up to this).
    batch_tick_s: Annotated[float, msgspec.Meta(ge=0.001, le=60.0)] = 0.5
    batch_max_bytes: Annotated[int, msgspec.Meta(ge=1024, le=1 << 30)] = 8 << 20
    # The plots' rows are held and sent as one chunk per entity this often (rr.send_columns: one native
    # call instead of one per sample); a plot shows its latest value at most this much later.
    plot_flush_s: Annotated[float, msgspec.Meta(ge=0.01, le=10.0)] = 0.5
    # After closing, rewrite the .rrd with merged chunks (`rerun rrd optimize`): an 80 s run goes from
    # ~1900 chunks to ~50 and half the size, in about 0.5 s. A failure keeps the file as written.
    compact_on_close: bool = True
    # Bounds of that rewrite, inside the launcher's 20 s SIGTERM grace: bigger files are left for
    # `rerun rrd optimize` by hand (the rewrite holds the whole recording in memory).
    compact_max_bytes: Annotated[int, msgspec.Meta(ge=0, le=1 << 40)] = 256 << 20
    compact_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=600.0)] = 10.0


class MonitorConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    monitor: MonitorParams = msgspec.field(default_factory=MonitorParams)


def load_config(path: str) -> MonitorConfig:
    cfg = load_toml(path, MonitorConfig)
    bad = sorted(set(cfg.monitor.rates) - THINNABLE)
    if bad:
        raise ValueError(f"config {path}: monitor.rates may thin only the periodic state streams "
                         f"{sorted(THINNABLE)}, not {bad}")
    check_tolerance(path, cfg.monitor.rest_tolerance)
    return cfg


def check_tolerance(path: str, tolerance: dict[str, dict[str, float]]) -> None:
    """Only periodic state streams, and only their numeric fields, may have a rest tolerance."""
    from services.interfaces import topics  # the registry: here only, the config module stays light

    for suffix, fields in tolerance.items():
        if suffix not in THINNABLE:
            raise ValueError(f"config {path}: monitor.rest_tolerance is for the periodic state streams "
                             f"{sorted(THINNABLE)}, not {suffix!r}")
        typ = topics.BY_SUFFIX[suffix].type
        assert typ is not None  # every THINNABLE stream is a typed message
        numeric = {f.name for f in msgspec.structs.fields(typ) if _base(f.type) in (float, int)}
        bad = sorted(set(fields) - numeric)
        if bad:
            raise ValueError(f"config {path}: monitor.rest_tolerance.{suffix!r}: no numeric field {bad} "
                             f"(has {sorted(numeric)})")


def _base(t: object) -> object:
    """The plain type of an Annotated[...] field (bool and enums are not numeric here)."""
    return getattr(t, "__origin__", t)


def session_settings(p: MonitorParams, prefix: str) -> dict[str, str]:
    """The monitor's own Zenoh session settings: the ingress thinning, and shared memory on or off."""
    out = downsampling(prefix, p.rates)
    if not p.shared_memory:
        out["transport/shared_memory/enabled"] = "false"
    return out


def downsampling(prefix: str, rates: dict[str, float]) -> dict[str, str]:
    """The Zenoh session settings that thin each listed stream to its rate on the way in (none: {})."""
    if not rates:
        return {}
    rules = [{"key_expr": f"{prefix}/{suffix}", "freq": float(hz)} for suffix, hz in sorted(rates.items())]
    return {"downsampling": json.dumps([{"id": "monitor-rates", "flows": ["ingress"], "messages": ["put"],
                                         "rules": rules}])}
