"""`swab rearm`: the operator's one action after an e-stop or a fault: what is latched and why, clear, re-arm."""

from __future__ import annotations

import logging
import queue
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import zenoh

from services.common.bus import RequestError, request
from services.common.keys import Keys
from services.common.latch import RELEASE_S, estop_payload_words
from services.common.messages import CodecError, decode
from services.interfaces.motors import MotorState, MotorStatus
from services.interfaces.platform import BaseState, BaseStatus
from services.interfaces.task import Rearm, Status, TaskReply, TaskState, TaskStateName
from services.interfaces.toolhead import SuctionState

from .clear import DEVICES, clear_latches

log = logging.getLogger(__name__)

# Exit codes, the same as the console's (services/console/errors.py): a service package keeps its own copy.
OK, FAILED, NO_STACK = 0, 1, 3
# How long the survey listens for e-stop samples: 5 repeat periods of an asserted source (20 ms). The devices
# decide with their own, longer window (RELEASE_S); this only spares the operator a refused clear.
LISTEN_S = 0.1
# How long the survey waits for each device's state (they publish at 50-100 Hz; the suction at its rate).
STATE_WAIT_S = 1.0


@dataclass
class Survey:
    """What is latched and why, before anything is cleared."""

    runner: TaskState | None = None
    runner_error: str = ""  # why the runner did not answer
    devices: dict[str, str | None] = field(default_factory=dict)  # device -> latch in words (None: not latched)
    estop_age_s: float | None = None  # the last e-stop sample seen while listening (None: none)
    estop_words: str = ""

    def anything(self) -> bool:
        faulted = self.runner is not None and self.runner.state == TaskStateName.FAULT
        return faulted or any(v is not None for v in self.devices.values())

    def lines(self) -> list[str]:
        out = []
        r = self.runner
        if r is None:
            out.append(f"  runner: no answer ({self.runner_error})")
        else:
            at = f" (run {r.run_id}, step {r.step}/{r.n_steps})" if r.run_id else ""
            err = f" - {r.last_error}" if r.last_error else ""
            mouth = "; the swab may be in the patient's mouth" if r.swab_in_mouth else ""
            out.append(f"  runner: {r.state.value}{at}{err}{mouth}")
        for d in DEVICES:
            if d not in self.devices:
                out.append(f"  {d}: no state within {STATE_WAIT_S:g} s (not running?)")
            else:
                why = self.devices[d]
                out.append(f"  {d}: " + ("not latched" if why is None else f"latched - {why}"))
        if self.estop_age_s is not None:
            out.append(f"  e-stop: {asserted_text(self.estop_age_s)} (by {self.estop_words})")
        else:
            out.append(f"  e-stop: released (no sample for {LISTEN_S * 1e3:.0f} ms)")
        return out


def asserted_text(age_s: float) -> str:
    """The devices' words for a held e-stop source (services/common/latch.py `ClearIntake.asserted`)."""
    return f"e-stop still asserted (last sample {age_s * 1e3:.0f} ms ago): release it first"


def _motors(m: MotorState) -> str | None:
    if m.status is MotorStatus.ESTOP:
        return "e-stop" + (f": {m.fault}" if m.fault else "")
    return f"fault: {m.fault or 'unknown'}" if m.status is MotorStatus.FAULT else None


def _platform(b: BaseState) -> str | None:
    return (b.fault or b.status.value) if b.status in (BaseStatus.ESTOP, BaseStatus.FAULT) else None


def _vision(s: SuctionState) -> str | None:
    return "suction e-stop (holding the pump and vent as they were)" if s.estop else None


READERS: dict[str, tuple[type[Any], Callable[[Any], str | None]]] = {
    "motors": (MotorState, _motors), "platform": (BaseState, _platform), "vision": (SuctionState, _vision),
}


def survey(session: zenoh.Session, keys: Keys, timeout_s: float) -> Survey:
    """Each device's latch from its state samples, the runner's state, and whether the e-stop still repeats."""
    got: queue.SimpleQueue[tuple[str, float, bytes]] = queue.SimpleQueue()

    def put(tag: str) -> Callable[[zenoh.Sample], None]:
        return lambda s: got.put((tag, time.monotonic(), s.payload.to_bytes()))  # a callback only enqueues

    state_keys = {"motors": keys.motors_state, "platform": keys.base_state, "vision": keys.tool_suction_state}
    subs = [session.declare_subscriber(k, put(d)) for d, k in state_keys.items()]
    subs.append(session.declare_subscriber(keys.safety_estop, put("estop")))
    sv = Survey()
    t0 = time.monotonic()
    try:
        try:
            sv.runner = request(session, keys.task_cmd, Status(id=_rid(), stamp_ns=time.time_ns(), seq=0),
                                TaskReply, timeout_s=timeout_s).state
        except RequestError as exc:
            sv.runner_error = str(exc)
        last_estop: tuple[float, bytes] | None = None

        def take(tag: str, at: float, data: bytes) -> None:
            nonlocal last_estop
            if tag == "estop":
                last_estop = (at, data)
            elif tag not in sv.devices:
                typ, words = READERS[tag]
                try:
                    sv.devices[tag] = words(decode(data, typ))
                except CodecError as exc:
                    log.warning("undecodable %s state: %s", tag, exc)

        deadline = t0 + min(STATE_WAIT_S, timeout_s)
        while True:
            now = time.monotonic()
            every = len(sv.devices) == len(READERS)
            if now >= deadline or (every and now - t0 >= LISTEN_S):
                break
            try:
                take(*got.get(timeout=max(0.001, (t0 + LISTEN_S if every else deadline) - now)))
            except queue.Empty:
                continue
        while True:  # what arrived while the runner answered, or in the last instant
            try:
                take(*got.get_nowait())
            except queue.Empty:
                break
        if last_estop is not None and time.monotonic() - last_estop[0] < RELEASE_S:
            sv.estop_age_s = time.monotonic() - last_estop[0]
            sv.estop_words = estop_payload_words(last_estop[1])
    finally:
        for s in subs:
            s.undeclare()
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
    sv = survey(session, keys, timeout_s)
    if sv.runner is None and not sv.devices:
        out.write(f"swab rearm: no stack answers ({sv.runner_error}) — start it with 'swab up'\n")
        return NO_STACK
    out.write("latched (what the devices and the runner report):\n" + "\n".join(sv.lines()) + "\n")
    if not sv.anything():
        state = sv.runner.state.value if sv.runner is not None else "not answering"
        out.write(f"nothing is latched and the runner is {state}: nothing to do\n")
        return OK
    if sv.estop_age_s is not None:
        out.write(f"swab rearm: {asserted_text(sv.estop_age_s)}; nothing was cleared\n")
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
        out.write(f"swab rearm: the runner refused the re-arm: {rep.reason}\n")
        return FAILED
    out.write(f"runner: re-armed, state {rep.state.state.value}{' (' + rep.reason + ')' if rep.reason else ''}\n")
    return OK


def operator_rearm(session: zenoh.Session, keys: Keys, reason: str, timeout_s: float, yes: bool,
                   out: TextIO | None = None, confirm: Callable[[str], bool] = ask) -> int:
    """The console's entry point (services/console/safety.py, services/task/cli.py)."""
    return rearm(session, keys, reason, yes, timeout_s, out or sys.stdout, confirm)
