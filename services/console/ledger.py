"""`swab ledger` (a table of the runs: the one place with patient ids) and `swab ledger forget` (a run's data)."""

from __future__ import annotations

import time
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from services.common.config import ConfigError

from .errors import FAILED, OK, USAGE, CliError, say
from .options import Config
from .progress import console
from .session import DEFAULT_CONFIGS, project_path

if TYPE_CHECKING:
    from services.task.ledger import Ledger

app = typer.Typer(help="The sample ledger: every run with its sample, patient, tube and outcome.",
                  invoke_without_command=True, no_args_is_help=False)
Db = Annotated[Path | None, typer.Option(
    "--db", metavar="FILE", show_default=False,
    help="the ledger (default: task.ledger in the config set's task.toml, in the project)")]


def ledger_path(db: Path | None, config: Path | None) -> Path:
    if db is not None:
        return db
    from services.task.config import load_config

    cfg = (config or DEFAULT_CONFIGS) / "task.toml"
    try:
        return project_path(load_config(str(cfg)).task.ledger)
    except ConfigError as exc:
        raise CliError(f"{exc} — pass --db FILE or --config DIR", USAGE) from None


def open_ledger(path: Path) -> Ledger:
    from services.task.ledger import Ledger

    if not path.is_file():
        raise CliError(f"swab ledger: no ledger at {path} — no run yet, or pass --db FILE", FAILED)
    return Ledger(path)


def _when(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9).strftime("%Y-%m-%d %H:%M:%S")


@app.callback()
def ledger(
    ctx: typer.Context,
    db: Db = None, config: Config = None,
    limit: Annotated[int, typer.Option(min=1, max=100_000, help="show at most this many runs, newest first")] = 50,
) -> int:
    """List the sample ledger (with the patient ids: it is the only place that has them)."""
    path = ledger_path(db, config)
    ctx.obj = path
    if ctx.invoked_subcommand is not None:
        return OK
    lg = open_ledger(path)
    try:
        rows = lg.runs(limit)
    finally:
        lg.close()
    t = Table(box=None, pad_edge=False, header_style="bold")
    for col in ("run", "started", "sample", "patient", "ref", "slot", "tube", "step", "outcome", "reason"):
        t.add_column(col, no_wrap=col != "reason", overflow="fold")
    for r in rows:
        patient = "(forgotten)" if r.forgotten_ns is not None else r.patient_id
        t.add_row(r.run_id, _when(r.start_ns), r.sample_id, patient, r.patient_ref or "-",
                  "-" if r.slot is None else str(r.slot), r.tube_id or "-", r.step, r.outcome, r.failure_reason or "")
    console().print(t)
    return OK


@app.command("forget")
def forget_cmd(
    ctx: typer.Context,
    run_ids: Annotated[list[str], typer.Argument(metavar="RUN_ID...", help="the runs whose data goes")],
    yes: Annotated[bool, typer.Option("--yes", help="do it (without: only say what would be deleted)")] = False,
    db: Db = None,
) -> int:
    """Delete runs' recordings (their run directory) and clear their patient in the ledger; the rows stay."""
    from services.task import forget

    lg = open_ledger(db or ctx.obj)
    try:
        try:
            plan = forget.plan(lg, run_ids)
        except forget.ForgetError as exc:
            raise CliError(f"swab ledger forget: {exc}; nothing was deleted", FAILED) from None
        if not yes:
            say("would:\n  " + "\n  ".join(plan.lines()) + "\npass --yes to do it (it cannot be undone)")
            return USAGE
        try:
            clean = forget.apply(lg, plan, time.time_ns())
        except OSError as exc:
            raise CliError(f"swab ledger forget: {exc}; the ledger rows are unchanged, run it again", FAILED) from None
        say("done:\n  " + "\n  ".join(plan.lines()))
        if not clean:
            say(f"note: {lg.path}-wal may still hold the old values (a reader was busy): run this again when the "
              "task runner is idle or stopped")
    finally:
        lg.close()
    return OK
