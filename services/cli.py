"""The `swab` command: run a service, operate the running stack, inspect the bus, record and replay.

Built on typer: every command's help is generated from its options, a mistyped command gets a suggestion, and
every error ends in one line with the fix and a documented exit code (services/console/errors.py)."""

from __future__ import annotations

import importlib
import logging
import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from typer._click import exceptions as click_exc

from services.console import ledger, operate, passthrough, safety, status
from services.console.errors import FAILED, INTERRUPTED, OK, USAGE, CliError, exit_codes_text, first_line

app = typer.Typer(
    name="swab", add_completion=False, no_args_is_help=True, suggest_commands=True,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Cruciswab: operate the throat-swab robot's stack, run its services, inspect its bus.",
    epilog=exit_codes_text() + " `swab COMMAND --help` for a command's options.",
)
for sub in (operate.app, status.app, safety.app):
    for info in sub.registered_commands:
        info.rich_help_panel = info.rich_help_panel or "Operate the procedure"
        app.registered_commands.append(info)
app.add_typer(ledger.app, name="ledger", rich_help_panel="Operate the procedure")
passthrough.register(app)


def _mount_bustools() -> None:
    """`swab topics|echo|hz|call` from services/bustools (its typer app `cli.app`), once it is there."""
    try:
        mod = importlib.import_module("services.bustools.cli")
    except Exception as exc:  # absent, or broken mid-edit: every other command still works
        logging.getLogger("swab").debug("no bus tools: %s", exc)
        return
    sub = getattr(mod, "app", None)
    if isinstance(sub, typer.Typer):
        for info in sub.registered_commands:
            info.rich_help_panel = info.rich_help_panel or "Inspect the bus"
            app.registered_commands.append(info)




@app.command(rich_help_panel="Tools")
def workspace(
    config: Annotated[Path | None, typer.Option(metavar="TOML", help="the robot's geometry (default "
                                                "configs/robot.toml)", show_default=False)] = None,
    out: Annotated[Path | None, typer.Option(metavar="DIR", help="write PNG plots here (omit: numbers only)",
                                             show_default=False)] = None,
    samples: Annotated[int, typer.Option(min=1, max=10_000_000, help="random configurations to sample")] = 200_000,
    seed: Annotated[int, typer.Option(help="random seed")] = 0,
) -> int:
    """Sample the reachable workspace and compare it with the paper's; optionally write PNG plots."""
    from services.robot_model.workspace import main

    argv = [*(["--config", str(config.absolute())] if config else []), *(["--out", str(out.absolute())] if out else []),
            "--samples", str(samples), "--seed", str(seed)]
    return int(main(argv) or 0)


OWN = {c.name for c in app.registered_commands} | {"ledger"}


def _usage_line(exc: click_exc.UsageError) -> str:
    path = exc.ctx.command_path if exc.ctx is not None else "swab"
    return f"{path}: {exc.format_message().rstrip('.')} — see '{path} --help'"


def run(argv: list[str] | None = None) -> int:
    """Run `swab` with these arguments; returns the exit code (never raises, never prints a traceback)."""
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] not in OWN:
        _mount_bustools()  # imported only when asked for (or for the help and a suggestion): it costs ~0.3 s
    passthrough.one_line_usage_errors()
    try:
        rv = typer.main.get_command(app).main(args=args, prog_name="swab", standalone_mode=False)
    except CliError as exc:
        sys.stderr.write(exc.message + "\n")
        return exc.code
    except click_exc.NoArgsIsHelpError as exc:
        sys.stdout.write(exc.ctx.get_help() + "\n" if exc.ctx else "")
        return USAGE
    except click_exc.UsageError as exc:
        sys.stderr.write(_usage_line(exc) + "\n")
        return USAGE
    except click_exc.ClickException as exc:
        sys.stderr.write(f"swab: {exc.format_message()}\n")
        return exc.exit_code
    except (KeyboardInterrupt, typer.Abort):
        sys.stderr.write("interrupted\n")
        return INTERRUPTED
    except SystemExit as exc:  # argparse's --help (0), a service's own exit
        return exc.code if isinstance(exc.code, int) else (OK if exc.code is None else FAILED)
    except BrokenPipeError:
        return OK  # `swab ledger | head`
    except Exception as exc:  # a bug or an unforeseen failure: still one line; SWAB_DEBUG=1 shows the traceback
        if os.environ.get("SWAB_DEBUG") == "1":
            raise
        sys.stderr.write(f"swab: {type(exc).__name__}: {first_line(str(exc))} — SWAB_DEBUG=1 shows the traceback "
                         "(please report it)\n")
        return FAILED
    return int(rv) if isinstance(rv, int) else OK


def main(argv: list[str] | None = None) -> int:
    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
