"""`swab rearm`: the operator's one action after an e-stop or a fault: what is latched and why, clear, re-arm."""

from __future__ import annotations

import logging
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

import zenoh

from services.common.bus import RequestError, request
from services.common.keys import Keys
from services.common.latch import ASSERTED, DRY_REFUSED
from services.interfaces.task import Rearm, Status, TaskReply, TaskState, TaskStateName

from .clear import DEVICES, Answers, clear_latches, query_clear

log = logging.getLogger(__name__)

# Exit codes, the same as the console's (services/console/errors.py): a service package keeps its own copy.
OK, FAILED, NO_STACK = 0, 1, 3


@dataclass
class Survey:
    """What is latched and why, before anything is cleared: the runner's state and each device's dry run."""

    runner: TaskState | None = None
    runner_error: str = ""  # why the runner did not answer
    answers: Answers = field(default_factory=Answers)

    def anything(self) -> bool:
        faulted = self.runner is not None and self.runner.state == TaskStateName.FAULT
        return faulted or any(r.latched_reason is not None for r in self.answers.replies.values())

    def held(self) -> str | None:
        """A device's words for an e-stop still asserted (None: every device takes it for released)."""
        for d in DEVICES:
            r = self.answers.replies.get(d)
            if r is not None and ASSERTED in r.message:
                return f"{d}: {r.message.removeprefix(DRY_REFUSED)}"
        return None

    def lines(self, timeout_s: float) -> list[str]:
        out = []
        r = self.runner
        if r is None:
            out.append(f"  runner: no answer ({self.runner_error})")
        else:
            at = f" (run {r.run_id})" if r.run_id else ""
            err = f" - {r.last_error}" if r.last_error else ""
            mouth = "; the swab may be in the patient's mouth" if r.swab_in_mouth else ""
            out.append(f"  runner: {r.state.value}{at}{err}{mouth}")
        for d in DEVICES:
            a = self.answers.replies.get(d)
            if a is None:
                out.append(f"  {d}: no answer within {timeout_s:g} s (not running?)")
                continue
            why = "not latched" if a.latched_reason is None else f"latched - {a.latched_reason}"
            refused = "" if a.ok else f"; a clear is refused now: {a.message.removeprefix(DRY_REFUSED)}"
            out.append(f"  {d}: {why} (status {a.status}{', MOVING' if a.moving else ''}){refused}")
        return out + self.answers.problems


def survey(session: zenoh.Session, keys: Keys, reason: str, timeout_s: float) -> Survey:
    """The runner's state (task/cmd `Status`) and every device's latch in words (the clear's dry run: the
    devices' own decision, the e-stop release check included); nothing changes."""
    sv = Survey()
    try:
        sv.runner = request(session, keys.task_cmd, Status(id=_rid(), stamp_ns=time.time_ns(), seq=0), TaskReply,
                            timeout_s=timeout_s).state
    except RequestError as exc:
        sv.runner_error = str(exc)
    sv.answers = query_clear(session, keys, reason, timeout_s, dry_run=True)
    return sv


def _rid() -> str:
    return f"cli-{uuid.uuid4().hex[:12]}"


def ask(prompt: str) -> bool:
    """A y/N question on the terminal; anything but yes is no (and no terminal: no, pass --yes)."""
    if not sys.stdin.isatty():
        return False
    try:
        return input(prompt).strip().lower() in ("y", "yes")
    except EOFError:
        return False


def rearm(session: zenoh.Session, keys: Keys, reason: str, assume_yes: bool, timeout_s: float, out: TextIO,
          confirm: Callable[[str], bool] = ask) -> int:
    """Show what is latched and why, confirm, check the e-stop is released, clear every latch (safety/clear),
    re-arm the runner (Rearm); one line per device. Returns the exit code (OK, FAILED, NO_STACK)."""
    sv = survey(session, keys, reason, timeout_s)
    if sv.runner is None and not sv.answers.replies:
        out.write(f"swab rearm: no stack answers ({sv.runner_error}) — start it with 'swab up'\n")
        return NO_STACK
    out.write("latched (what the runner and the devices report):\n" + "\n".join(sv.lines(timeout_s)) + "\n")
    if not sv.anything():
        state = sv.runner.state.value if sv.runner is not None else "not answering"
        out.write(f"nothing is latched and the runner is {state}: nothing to do\n")
        return OK
    held = sv.held()
    if held is not None:
        out.write(f"swab rearm: {held}; nothing was cleared\n")
        return FAILED
    if not assume_yes and not confirm("clear every latch and re-arm the runner? [y/N] "):
        out.write("swab rearm: not confirmed (on a terminal answer y, in a script pass --yes); nothing was cleared\n")
        return FAILED
    cleared, lines = clear_latches(session, keys, reason, timeout_s)
    out.write("clear (safety/clear):\n" + "\n".join(lines) + "\n")
    if not cleared:
        out.write("swab rearm: a device did not clear its latch (its line says why): not re-armed\n")
        return FAILED
    if sv.runner is None or sv.runner.state != TaskStateName.FAULT:
        out.write("runner: not in fault, nothing to re-arm; the devices are cleared\n")
        return OK
    try:
        rep = request(session, keys.task_cmd, Rearm(id=_rid(), stamp_ns=time.time_ns(), seq=0), TaskReply,
                      timeout_s=timeout_s)
    except RequestError as exc:
        out.write(f"swab rearm: the runner did not answer the re-arm: {exc}\n")
        return FAILED
    if not rep.accepted:
        out.write(f"swab rearm: the devices are cleared, but the runner refused the re-arm: {rep.reason}\n")
        return FAILED
    out.write(f"runner: re-armed, state {rep.state.state.value}{' (' + rep.reason + ')' if rep.reason else ''}\n")
    return OK


def operator_rearm(session: zenoh.Session, keys: Keys, reason: str, timeout_s: float, yes: bool,
                   out: TextIO | None = None, confirm: Callable[[str], bool] = ask) -> int:
    """The console's entry point (services/console/safety.py, services/task/cli.py)."""
    return rearm(session, keys, reason, yes, timeout_s, out or sys.stdout, confirm)
