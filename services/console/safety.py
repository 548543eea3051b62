"""`swab estop` and `swab rearm`: the operator's e-stop, and the way back after it."""

from __future__ import annotations

import importlib
import time
from typing import Annotated

import typer
import zenoh

from services.common.bus import publisher_options
from services.common.keys import Keys
from services.common.messages import encode
from services.interfaces.safety import EStop
from services.interfaces.task import Rearm

from .errors import FAILED, OK, CliError, say
from .options import Config, Connect, Insecure, Pki, Prefix, Timeout, build, bus_opts
from .session import BusOpts, operator_session, task_command

app = typer.Typer()
ESTOP_REPEAT_S = 1.0
ESTOP_PERIOD_S = 0.02


def publish_estop(session: zenoh.Session, keys: Keys, reason: str, repeat_s: float = ESTOP_REPEAT_S) -> int:
    """Publish the e-stop every ESTOP_PERIOD_S for `repeat_s` (at least once); returns how many were sent.

    One sample reaches only who is connected at that instant; the devices latch on the first they get,
    so the repeats cost nothing and cover a short cut-off."""
    pub = session.declare_publisher(keys.safety_estop, **publisher_options(keys.safety_estop, keys.prefix))
    try:
        n, t0 = 0, time.monotonic()
        while True:
            pub.put(encode(EStop(stamp_ns=time.time_ns(), seq=n, source="cli", reason=reason[:1024])))
            n += 1
            if time.monotonic() - t0 + ESTOP_PERIOD_S > repeat_s:
                return n
            # A CLI, not a control loop: pacing by sleep is enough here.
            time.sleep(max(0.0, t0 + n * ESTOP_PERIOD_S - time.monotonic()))
    finally:
        pub.undeclare()


@app.command()
def estop(
    reason: Annotated[str, typer.Option(help="why, for every device's latch and the ledger")] = "operator e-stop",
    repeat_s: Annotated[float, typer.Option(min=0.0, max=60.0, help="keep publishing this long, s")] = ESTOP_REPEAT_S,
    connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """Publish an e-stop every 20 ms for about 1 s: every actuator latches the first it gets, until `swab rearm`."""
    opts = bus_opts(connect, prefix, timeout, config, pki, insecure)
    with operator_session(opts) as (session, keys):
        n = publish_estop(session, keys, reason, repeat_s)
    say(f"e-stop published ({n} times over {repeat_s:g} s)")
    return OK


def _recover(opts: BusOpts, reason: str, yes: bool) -> int | None:
    """The recovery helper's operator flow (services/task/recover.py), once it exists; None: not there yet."""
    try:
        mod = importlib.import_module("services.task.recover")
    except ImportError:
        return None
    flow = getattr(mod, "operator_rearm", None) or getattr(mod, "rearm", None)
    if flow is None:
        return None
    with operator_session(opts) as (session, keys):
        return int(flow(session, keys, reason=reason, timeout_s=opts.timeout_s, yes=yes))


@app.command()
def rearm(
    reason: Annotated[str, typer.Option(help="why, for the devices' events (at most 256 characters)")] =
    "operator re-arm",
    yes: Annotated[bool, typer.Option("--yes", help="do not ask for confirmation")] = False,
    connect: Connect = None, prefix: Prefix = "swab", timeout: Timeout = 5.0,
    config: Config = None, pki: Pki = None, insecure: Insecure = False,
) -> int:
    """After the e-stop source was released: clear every device's latch, then leave fault for idle."""
    opts = bus_opts(connect, prefix, timeout, config, pki, insecure)
    done = _recover(opts, reason, yes)
    if done is not None:
        return done
    from services.task.clear import clear_latches

    with operator_session(opts) as (session, keys):
        cleared, lines = clear_latches(session, keys, reason, opts.timeout_s)
        say("clear (safety/clear):\n" + "\n".join(lines))
        if not cleared:
            raise CliError("swab rearm: a device did not clear its latch: not re-armed — release the e-stop "
                           "source, then `swab rearm` again", FAILED)
        rep = task_command(session, keys, opts, build(Rearm, {}), "rearm")
    if not rep.accepted:
        raise CliError(f"swab rearm: refused: {rep.reason}", FAILED)
    say(f"rearm: accepted; state {rep.state.state.value}")
    return OK
