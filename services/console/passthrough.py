"""The commands whose own argparse parsers stay (the services, `up`, `demo`, `record`, `replay`, `certs`,
`kinematics-demo`, `monitor`): handed their arguments as given, run from the project root.

The services and the stack resolve their configs' relative paths in the project (as `swab up` runs them), so a
command run from anywhere changes into the project first, with the caller's own path arguments made absolute."""

from __future__ import annotations

import argparse
import importlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import typer

from .errors import USAGE, CliError
from .session import ROOT

# Each service: its default config. `swab <name>` runs it like `python -m services.<name>`.
SERVICE_CONFIGS = {
    "kinematics": "configs/kinematics.toml",
    "motors": "configs/motors.toml",
    "vision": "configs/vision.toml",
    "task": "configs/task.toml",
    "sim": "configs/sim.toml",
    "platform": "configs/platform.toml",
}
SERVICE_HELP = {
    "kinematics": "Run the kinematics service: FK / IK / plan queryables and the estimated robot state.",
    "motors": "Run the motors service: the eight cable steppers (profiles, limits, homing, e-stop, watchdog).",
    "vision": "Run the tool head: camera and fiducials, suction cup, tip force.",
    "task": "Run the task runner: the sampling procedure's state machine and the ledger.",
    "sim": "Run the simulated station and world (simulation only).",
    "platform": "Run the base stage: goto/move/stop, e-stop, deadman (`sim` or `serial` backend).",
}
SERVICE_PATHS = ("--config", "--pki")
PASS = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}


def absolute(argv: list[str], options: tuple[str, ...]) -> list[str]:
    """The values of these path options made absolute against the caller's working directory."""
    out, it = [], iter(argv)
    for a in it:
        name, eq, value = a.partition("=")
        if name in options and eq:
            out.append(f"{name}={_abs(value)}")
        elif a in options:
            out += [a, _abs(next(it, ""))]
        else:
            out.append(a)
    return out


def _abs(value: str) -> str:
    return str(Path(value).expanduser().absolute()) if value else value


def in_project(argv: list[str], options: tuple[str, ...]) -> list[str]:
    args = absolute(argv, options)
    os.chdir(ROOT)
    return args


def _argparse_error(self: argparse.ArgumentParser, message: str) -> NoReturn:
    raise CliError(f"{self.prog}: {message} — see '{self.prog} --help'", USAGE)


def one_line_usage_errors() -> None:
    """argparse's errors as the rest of `swab` gives them: one line with where to look (instead of the usage
    block and the error); this process is the CLI, so its parsers all may."""
    argparse.ArgumentParser.error = _argparse_error  # type: ignore[method-assign]


def _service(name: str) -> Callable[[typer.Context], int]:
    def command(ctx: typer.Context) -> int:
        from services.common.config import run_service_cli

        cfg_mod = importlib.import_module(f"services.{name}.config")
        svc_mod = importlib.import_module(f"services.{name}.service")
        args = in_project(list(ctx.args), SERVICE_PATHS)
        return run_service_cli(name, SERVICE_CONFIGS[name], cfg_mod.load_config, svc_mod.main, args)

    command.__doc__ = SERVICE_HELP[name]
    return command


def register(app: typer.Typer) -> None:
    for name in SERVICE_CONFIGS:
        app.command(name, context_settings=PASS, add_help_option=False, rich_help_panel="Services")(_service(name))

    @app.command(context_settings=PASS, add_help_option=False, rich_help_panel="Services")
    def monitor(ctx: typer.Context) -> int:
        """Run the monitor: log everything to Rerun (`--save`, `--serve`, `--spawn`)."""
        from services.monitor.cli import cli

        return int(cli(in_project(list(ctx.args), (*SERVICE_PATHS, "--save", "--station"))) or 0)

    @app.command(context_settings=PASS, add_help_option=False, rich_help_panel="Tools")
    def up(ctx: typer.Context) -> int:
        """Start the router and every service (`swab up --backend sim|real --config DIR`); Ctrl-C stops it."""
        from services.stack.up import cli

        return cli(in_project(list(ctx.args), ("--config", "--pki", "--log-dir")))

    @app.command(context_settings=PASS, add_help_option=False, rich_help_panel="Tools")
    def demo(ctx: typer.Context) -> int:
        """The simulated stack runs the whole procedure, recorded to runs/<id>/ (what `make demo` runs)."""
        from services.demo import main

        return main(in_project(list(ctx.args), ("--config", "--out")))

    @app.command("kinematics-demo", context_settings=PASS, add_help_option=False, rich_help_panel="Tools")
    def kinematics_demo(ctx: typer.Context) -> int:
        """The kinematics service alone, queried over Zenoh, with workspace plots."""
        from services.kinematics.demo import main

        return int(main(in_project(list(ctx.args), ("--out",))) or 0)

    @app.command(context_settings=PASS, add_help_option=False, rich_help_panel="Tools")
    def certs(ctx: typer.Context) -> int:
        """The deployment's TLS certificates: `swab certs init|check|issue|show`."""
        from services.common.pki_cli import main

        return main(list(ctx.args))

    @app.command(context_settings=PASS, add_help_option=False, rich_help_panel="Recordings")
    def record(ctx: typer.Context) -> int:
        """Record every sample, token and command to MCAP (`swab record -o FILE.mcap [KEYS...]`)."""
        from services.record.cli import record_main

        return record_main(list(ctx.args))

    @app.command(context_settings=PASS, add_help_option=False, rich_help_panel="Recordings")
    def replay(ctx: typer.Context) -> int:
        """Replay a recording onto a bus, check it, or convert it (`swab replay FILE.mcap [--to-rerun OUT.rrd]`)."""
        from services.record.cli import replay_main

        return replay_main(list(ctx.args))
