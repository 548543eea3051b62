"""Command line of the monitor: the shared service flags plus the Rerun sinks."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from services.common.config import run_service_cli, service_argparser

from .config import MonitorConfig, load_config
from .service import main

DEFAULT_CONFIG = "configs/monitor.toml"


def sink_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="swab monitor", add_help=False,
                                 description="Rerun sinks (override [monitor] in the config):")
    add_sink_args(ap)
    return ap


def add_sink_args(ap: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    bo = argparse.BooleanOptionalAction
    ap.add_argument("--save", metavar="OUT.rrd", default=None, help="write the recording to this .rrd ('' = none)")
    ap.add_argument("--serve", action=bo, default=None,
                    help="host a gRPC server and the web viewer for remote viewers")
    ap.add_argument("--spawn", action=bo, default=None, help="open a local native viewer connected to the monitor")
    ap.add_argument("--web-viewer", action=bo, default=None, help="with --serve: also host the web viewer")
    ap.add_argument("--bind", default=None, metavar="IP", help="interface for --serve (default 127.0.0.1)")
    ap.add_argument("--grpc-port", type=int, default=None, help="gRPC server port (default [monitor] grpc_port, 9877)")
    ap.add_argument("--web-port", type=int, default=None, help="web viewer port (default 9090)")
    ap.add_argument("--recording-id", default=None, help="Rerun recording id (e.g. the run id)")
    ap.add_argument("--station", default=None, metavar="TOML", help="station file for the static scene")


def help_text() -> str:
    """One help screen: the shared service flags and the Rerun sinks together."""
    ap = service_argparser("monitor", DEFAULT_CONFIG)
    ap.description = "Run the monitor: log every sample to Rerun."
    add_sink_args(ap.add_argument_group("Rerun sinks (override [monitor] in the config)"))
    return ap.format_help()


def apply(cfg: MonitorConfig, args: argparse.Namespace) -> MonitorConfig:
    m = cfg.monitor
    for name in ("save", "serve", "spawn", "web_viewer", "bind", "grpc_port", "web_port", "recording_id", "station"):
        value: Any = getattr(args, name)
        if value is not None:
            setattr(m, name, value)
    return cfg


def cli(argv: list[str] | None = None) -> int:
    """`python -m services.monitor` / `swab monitor`: sink flags here, everything else is the shared CLI."""
    argv = sys.argv[1:] if argv is None else argv
    sp = sink_parser()
    args, rest = sp.parse_known_args(argv)
    if "-h" in rest or "--help" in rest:
        sys.stdout.write(help_text())
        return 0
    return run_service_cli("monitor", DEFAULT_CONFIG, lambda path: apply(load_config(path), args), main, rest)
