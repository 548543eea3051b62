"""`swab run|follow|pause|resume|confirm|retreat|abort|swab-out|refill`: the task runner's commands."""

from __future__ import annotations

import sys
from typing import Annotated

import msgspec
import typer
import zenoh

from services.common.keys import Keys
from services.interfaces.task import (
    Abort,
    ClearSwab,
    Confirm,
    Pause,
    Refill,
    Resume,
    Retreat,
    Start,
    Status,
    TaskReply,
    TaskStateName,
)

from .errors import FAILED, INTERRUPTED, OK, CliError, say
from .follow import ended, follow, summary
from .options import Config, Connect, Insecure, Pki, Prefix, Timeout, build, bus_opts
from .progress import RunDisplay
from .session import BusOpts, operator_session, task_command

app = typer.Typer()
DETACHED = "detached; the run goes on — `swab follow` to watch it again"
MaxTime = Annotated[float, typer.Option(min=1.0, max=86_400.0, help="stop following after this long, s")]


def send(opts: BusOpts, cmd: msgspec.Struct, name: str) -> TaskReply:
    with operator_session(opts) as (session, keys):
        rep = task_command(session, keys, opts, cmd, name)
    if not rep.accepted:
        raise CliError(f"swab {name}: refused: {rep.reason}", FAILED)
    return rep


def _simple(name: str, cmd: msgspec.Struct, opts: BusOpts) -> int:
    rep = send(opts, cmd, name)
    st = rep.state
    say(f"{name}: accepted{' (' + rep.reason + ')' if rep.reason else ''}; state {st.state.value}"
          f"{' - ' + st.last_error if st.last_error else ''}")
    return OK


def _watch(session: zenoh.Session, keys: Keys, opts: BusOpts, run_id: str | None, max_time: float,
           started: bool = False) -> int:
    """Follow a run to its end: exit 0 on success, 1 otherwise; Ctrl-C detaches (130)."""
    if run_id is None or not started:
        st = task_command(session, keys, opts, build(Status, {}), "follow").state
        if run_id is not None and st.run_id != run_id:
            raise CliError(f"swab follow: run {run_id} is not the runner's current run ({st.run_id or 'none'}) — "
                           "`swab ledger` says how it ended", FAILED)
        if st.run_id is None or (run_id is None and ended(st)):
            last = f" (the last: {summary(st)})" if st.run_id else ""
            raise CliError(f"swab follow: no run in progress{last} — start one with 'swab run'", FAILED)
        run_id = st.run_id
        say(f"following run {run_id} (Ctrl-C detaches)")
    try:
        with RunDisplay() as display:
            final = follow(session, keys, run_id, max_time, display)
    except KeyboardInterrupt:
        sys.stderr.write(DETACHED + "\n")
        return INTERRUPTED
    if final is None:
        raise CliError(f"swab follow: run {run_id} did not end within {max_time:g} s — `swab follow {run_id}` "
                       "to keep watching", FAILED)
    say(summary(final))
    return OK if final.state == TaskStateName.DONE else FAILED


@app.command()
def run(
    procedure: Annotated[str, typer.Argument(help="the procedure to run (configs/procedure.toml), e.g. nucleic-acid")],
    sample: Annotated[str, typer.Option(help="the sample's id (the tube's label): letters, digits, _ . : -")],
    patient: Annotated[str, typer.Option(help="the patient's id: stored only in the ledger; the bus carries a "
                                              "pseudonym")],
    force: Annotated[bool, typer.Option("--force", help="reuse a sample id the ledger already has")] = False,
    max_time: MaxTime = 600.0, connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """Start a procedure and follow it to the end (Ctrl-C detaches; the run goes on)."""
    opts = bus_opts(connect, prefix, timeout, config, pki, insecure)
    cmd = build(Start, {"sample_id": "--sample", "patient_id": "--patient", "procedure": "PROCEDURE"},
                procedure=procedure, sample_id=sample, patient_id=patient, force=force)
    with operator_session(opts) as (session, keys):
        rep = task_command(session, keys, opts, cmd, "run")
        if not rep.accepted:
            raise CliError(f"swab run: refused: {rep.reason}", FAILED)
        st = rep.state
        try:
            say(f"run {st.run_id}: sample {sample}, patient {st.patient_ref} (the ledger links the two; Ctrl-C "
                "detaches)")
            return _watch(session, keys, opts, st.run_id, max_time, started=True)
        except KeyboardInterrupt:  # between the start and the display: the run was started all the same
            sys.stderr.write(DETACHED + "\n")
            return INTERRUPTED


@app.command("follow")
def follow_cmd(
    run_id: Annotated[str | None, typer.Argument(metavar="[RUN]", help="the run id (default: the one in progress)",
                                                 show_default=False)] = None,
    max_time: MaxTime = 600.0, connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """Attach to the running procedure and show its progress to the end (Ctrl-C detaches again)."""
    opts = bus_opts(connect, prefix, timeout, config, pki, insecure)
    with operator_session(opts) as (session, keys):
        return _watch(session, keys, opts, run_id, max_time)


def _plain(name: str, cls: type[msgspec.Struct], doc: str) -> None:
    def command(connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
                config: Config = None, pki: Pki = None, insecure: Insecure = False) -> int:
        return _simple(name, build(cls, {}), bus_opts(connect, prefix, timeout, config, pki, insecure))

    command.__doc__ = doc
    app.command(name)(command)


_plain("pause", Pause, "Finish the current motion segment, then hold.")
_plain("resume", Resume, "Go on after a pause.")
_plain("confirm", Confirm, "Pass the operator's gate in front of the mouth (only while the run waits for it).")
_plain("retreat", Retreat, "After a fault with the swab in the mouth (devices cleared): withdraw it slowly.")


@app.command()
def abort(
    reason: Annotated[str, typer.Option(help="why, for the ledger and the events")] = "operator abort",
    connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """Abort the run: stop, withdraw and go home (the ledger says `aborted`)."""
    return _simple("abort", build(Abort, {"reason": "--reason"}, reason=reason),
                   bus_opts(connect, prefix, timeout, config, pki, insecure))


@app.command("swab-out")
def swab_out(
    confirm: Annotated[str, typer.Option("--confirm", metavar="TEXT",
                                         help="who checked that the swab is out of the mouth, and how (3-256 chars)")],
    connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """After a restart held an interrupted run: confirm the swab is out of the patient's mouth (in the ledger)."""
    return _simple("swab-out", build(ClearSwab, {"confirmation": "--confirm"}, confirmation=confirm),
                   bus_opts(connect, prefix, timeout, config, pki, insecure))


@app.command()
def refill(
    slot: Annotated[list[int] | None, typer.Option("--slot", help="only this holder slot (repeatable; default all)",
                                                   show_default=False)] = None,
    tube: Annotated[list[str] | None, typer.Option("--tube", help="only this tube (repeatable; default all)",
                                                   show_default=False)] = None,
    connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """The holder and the rack were reloaded: the slots are full and the tubes free again."""
    return _simple("refill", build(Refill, {"slots": "--slot", "tubes": "--tube"}, slots=slot, tubes=tube),
                   bus_opts(connect, prefix, timeout, config, pki, insecure))


__all__ = ["app", "send"]
