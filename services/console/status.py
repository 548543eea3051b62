"""`swab status`: the runner's state, step, pause/confirm, sample, elapsed time, last error and every service's
liveliness, from one liveliness get and one query (well under a second)."""

from __future__ import annotations

import time

import typer

from services.interfaces.task import Status, TaskState

from .errors import OK, say
from .follow import outcome
from .options import Config, Connect, Insecure, Pki, Prefix, Timeout, build, bus_opts
from .session import no_stack, operator_session, task_command

app = typer.Typer()
# The stack's services (services/stack), in the order `swab up` starts them; sim and monitor may be absent.
SERVICES = ("sim", "platform", "kinematics", "motors", "vision", "task", "monitor")


def lines(st: TaskState, alive: list[str], took_s: float) -> list[str]:
    if st.paused:
        hold = "paused (`swab resume`)"
    elif st.waiting_confirm:
        hold = "waiting for the operator (`swab confirm`)"
    else:
        hold = "no"
    run = "-" if st.run_id is None else f"{st.run_id} ({outcome(st)})"
    others = [a for a in alive if a not in SERVICES]
    svc = "  ".join(f"{n} {'up' if n in alive else 'DOWN'}" for n in SERVICES)
    return [
        f"state       {st.state.value}",
        f"step        {st.step}/{st.n_steps}{' - ' + st.phase if st.phase else ''}",
        f"paused      {hold}",
        f"run         {run}",
        f"sample      {st.sample_id or '-'} (patient {st.patient_ref or '-'})",
        f"elapsed     {st.elapsed_s:.1f} s",
        f"last error  {st.last_error or '-'}",
        f"swab        {'maybe in the mouth' if st.swab_in_mouth else 'not in the mouth'}; slots full "
        f"{st.slots_full}; tubes free {st.tubes_free}",
        f"services    {svc}" + (f"  (also: {', '.join(others)})" if others else ""),
        f"(answered in {took_s * 1000:.0f} ms)",
    ]


@app.command()
def status(
    connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """The runner's state, step, pause or confirm, sample, elapsed time, last error and each service's liveliness."""
    opts = bus_opts(connect, prefix, timeout, config, pki, insecure)
    with operator_session(opts) as (session, keys):
        t0 = time.monotonic()
        # The router answers a liveliness get from its own table at once (no subscription to wait on): who is
        # up, and whether a runner is there to ask at all.
        tokens = session.liveliness().get(keys.alive_all, timeout=min(timeout, 1.0))
        alive = [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in tokens if r.ok is not None]
        if "task" not in alive:
            raise no_stack(opts, "no task runner answers")
        rep = task_command(session, keys, opts, build(Status, {}), "status")
        took = time.monotonic() - t0
    say("\n".join(lines(rep.state, sorted(set(alive)), took)))
    return OK
