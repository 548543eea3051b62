"""Typed TOML configuration: a broken file fails at start-up with the file and field named."""

from __future__ import annotations

import argparse
import logging
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import msgspec

from services.common import realtime

T = TypeVar("T")


class ConfigError(ValueError):
    pass


def load_toml(path: str | Path, typ: type[T]) -> T:
    """Decode a TOML file into `typ` (a msgspec Struct); unknown keys, wrong types and bounds are errors."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc.strerror}") from exc
    try:
        return msgspec.toml.decode(data, type=typ)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"config {p}: {exc}") from exc
    except msgspec.DecodeError as exc:
        raise ConfigError(f"config {p} is not valid TOML: {exc}") from exc


def resolve(base: str | Path, rel: str) -> Path:
    """A path from a config, relative to the working directory if it exists there, else to the config."""
    p = Path(rel)
    if p.is_absolute() or p.exists():
        return p
    return Path(base).parent / p


def service_argparser(name: str, default_config: str) -> argparse.ArgumentParser:
    """The command line every service shares (`python -m services.<name>` and `swab <name>`)."""
    ap = argparse.ArgumentParser(prog=f"swab {name}", description=f"Run the {name} service.")
    ap.add_argument("--config", default=default_config, help=f"service config (default {default_config})")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="zenoh endpoint to connect to, e.g. tls/127.0.0.1:7447 (overrides the zenoh file)")
    ap.add_argument("--prefix", default=None, help="key-expression prefix (overrides [bus].prefix)")
    ap.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE", dest="overrides",
                    help="override one config value, e.g. --set task.ledger=runs/x/ledger.sqlite (VALUE is TOML)")
    ap.add_argument("--pki", default=None, metavar="DIR",
                    help="the deployment's certificates (overrides [bus].pki; default .swab/pki)")
    ap.add_argument("--insecure", action="store_true",
                    help="plain TCP without authentication or access control (development only; logged loudly)")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                    help="log verbosity")
    return ap


def apply_overrides(cfg: T, overrides: list[str]) -> T:
    """Set dotted keys in a config Struct; the result is validated like the file (same bounds and errors)."""
    if not overrides:
        return cfg
    data = msgspec.to_builtins(cfg)
    for item in overrides:
        path, sep, raw = item.partition("=")
        if not sep or not path:
            raise ConfigError(f"--set {item!r}: expected TABLE.KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # a bare word is a string: --set task.ledger=runs/a.sqlite
        node = data
        *parents, leaf = path.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"--set {item!r}: no table {p!r}")
            node = node[p]
        node[leaf] = value
    try:
        return msgspec.convert(data, type(cfg))
    except msgspec.ValidationError as exc:
        raise ConfigError(f"--set {', '.join(overrides)}: {exc}") from exc


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


def run_service_cli(
    name: str, default_config: str, load: Callable[[str], Any], main: Callable[[Any, str], None],
    argv: list[str] | None = None,
) -> int:
    """Shared body of every service's `__main__`: parse, load the config, apply overrides, run."""
    args = service_argparser(name, default_config).parse_args(argv)
    setup_logging(args.log_level)
    realtime.apply(name)  # before any Zenoh session: its threads inherit the policy
    try:
        cfg = apply_overrides(load(args.config), args.overrides)
    except (ConfigError, ValueError) as exc:
        sys.stderr.write(f"swab {name}: {exc}\n")
        return 2
    if args.connect:
        cfg.bus.connect = args.connect
    if args.prefix:
        cfg.bus.prefix = args.prefix
    if args.pki:
        cfg.bus.pki = args.pki
    if args.insecure:
        cfg.bus.insecure = True
    try:
        main(cfg, args.config)
    except (ConfigError, ValueError, RuntimeError) as exc:
        logging.getLogger(name).error("%s", exc)
        return 1
    return 0
