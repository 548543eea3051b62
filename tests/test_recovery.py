"""Recovery after an e-stop on the whole simulated stack: refused while held, then `swab rearm`, then a full run."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.common.keys import Keys
from services.common.messages import decode, encode
from services.interfaces.motors import MotorState, MotorStatus
from services.interfaces.platform import BaseState, BaseStatus
from services.interfaces.safety import EStop
from services.interfaces.task import TaskStateName as S
from services.interfaces.toolhead import SuctionState
from services.task import recover
from services.task.clear import clear_latches, query_clear

from .conftest import ROOT
from .latch_client import clear, wait_released
from .stack_util import Watch, config_dir, start_run, watched_stack

pytestmark = pytest.mark.integration

NOMINAL = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release",
           "home", "done"]
WORDS = 'cli (operator): "patient moved"'


def swab(ep: str, *args: str) -> list[str]:
    """The real `swab` command against this stack (plain TCP: SWAB_INSECURE, set by conftest, is inherited)."""
    return [sys.executable, "-m", "services.cli", *args, "--connect", ep]


class Latches:
    """Each device's latch from its state samples (motors, stage, suction), with waits on them."""

    def __init__(self, session, keys: Keys) -> None:
        self.latched: dict[str, bool] = {}
        self.motors: list[MotorState] = []
        self._cv = threading.Condition()
        kinds = (("motors", keys.motors_state, MotorState, lambda m: m.status is MotorStatus.ESTOP),
                 ("platform", keys.base_state, BaseState, lambda b: b.status is BaseStatus.ESTOP),
                 ("vision", keys.tool_suction_state, SuctionState, lambda x: x.estop))
        self._subs = [session.declare_subscriber(k, self._on(d, t, f)) for d, k, t, f in kinds]

    def _on(self, device: str, typ: type, latched):
        return lambda s: self._add(device, decode(s.payload.to_bytes(), typ), latched)

    def _add(self, device: str, msg: object, latched) -> None:
        with self._cv:
            self.latched[device] = latched(msg)
            if device == "motors":
                self.motors.append(msg)  # type: ignore[arg-type]
            self._cv.notify_all()

    def wait_all(self, timeout_s: float) -> None:
        with self._cv:
            ok = self._cv.wait_for(lambda: len(self.latched) == 3 and all(self.latched.values()), timeout_s)
        assert ok, f"not every device latched the e-stop: {self.latched}"

    def motors_after(self, k: int, timeout_s: float) -> list[MotorState]:
        """The motor states received after the first `k`, waiting for at least one (the motors publish at
        their rest rate: a busy machine may deliver none within a short query)."""
        with self._cv:
            self._cv.wait_for(lambda: len(self.motors) > k, timeout_s)
            return self.motors[k:]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def never_asked(question: str) -> bool:
    raise AssertionError(f"asked {question!r} while the e-stop is still asserted")


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[tuple[str, object, Watch]]:
    cfg = config_dir(tmp_path, services=["sim", "platform", "kinematics", "motors", "vision", "task"])
    with watched_stack(cfg, tmp_path / "logs") as (ep, _, session, watch):
        yield ep, session, watch


def test_estop_mid_run_refused_while_held_then_swab_rearm_and_a_full_run(stack) -> None:
    ep, session, watch = stack
    keys = Keys("swab")
    start_run(session, keys, "S1")

    def arm_moving() -> bool:
        return any(e.kind == "command" and e.trigger == "Trajectory" for e in watch.events)

    watch.wait(arm_moving, 60, "the first arm motion of the run")
    latches = Latches(session, keys)
    repeats = threading.Event()
    estops = session.declare_subscriber(
        keys.safety_estop, lambda s: decode(s.payload.to_bytes(), EStop).seq >= 2 and repeats.set())
    # The e-stop at once, on the way to the swab (its first sample, as `swab estop` sends it), then `swab estop`
    # still repeating: a held source, a sample every 20 ms until it is stopped.
    session.put(keys.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=0, source="cli",
                                                reason="patient moved")))
    held = subprocess.Popen(swab(ep, "estop", "--reason", "patient moved", "--repeat-s", "50"), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert repeats.wait(30), "swab estop did not start repeating"
        watch.wait(lambda: watch.reached(S.FAULT), 30, "the run to fault on the e-stop")
        watch.wait(lambda: watch.states[-1].state == S.FAULT and bool(watch.last_error()), 5, "the fault's state")
        latches.wait_all(10)
        err = watch.last_error() or ""
        # The reason in words, never the payload.
        assert WORDS in err and "{" not in err and "stamp_ns" not in err, err
        assert not watch.states[-1].swab_in_mouth  # e-stopped on the way to the swab: re-arm is allowed

        # Held: every device refuses the clear, names why, and nothing moves.
        k = len(latches.motors)
        ok, errors = clear(session, keys, "held-1", reason="too early")
        assert not errors and sorted(ok) == ["motors", "platform", "vision"], (ok, errors)
        for dev, rep in ok.items():
            assert not rep.ok and not rep.cleared, (dev, rep)
            assert "e-stop still asserted (last sample " in rep.message and "ms ago): release it first" in \
                rep.message, (dev, rep.message)
            assert rep.latched_reason is not None and WORDS in rep.latched_reason, (dev, rep.latched_reason)
            assert not rep.moving, (dev, rep)
        ms = latches.motors_after(k, 5.0)
        assert ms and all(m.status is MotorStatus.ESTOP and all(x.velocity_mm_s == 0.0 for x in m.motors)
                          for m in ms), [m.status for m in ms]
        # The operator's tool sees the source still held and clears nothing (the devices' answers above are
        # the rule; this only spares a refused clear).
        out = io.StringIO()
        code = recover.rearm(session, keys, "too early", False, 5.0, out, never_asked)
        text = out.getvalue()
        assert code == recover.FAILED and "e-stop still asserted (last sample" in text, text
        assert "nothing was cleared" in text and "clear (safety/clear)" not in text, text
        cleared_now, lines = clear_latches(session, keys, "still too early", 5.0)
        assert not cleared_now and all("STILL LATCHED" in ln for ln in lines), lines
    finally:
        held.terminate()  # released: the e-stop source stops repeating
        out_estop = held.communicate(timeout=30)[0]
        estops.undeclare()
    assert held.returncode in (0, -15), out_estop
    # Released: once the release window has passed without a sample the devices would take a clear.
    wait_released(time.time_ns(), margin_s=0.2)  # the last sample went out before the process ended
    try:
        dry = query_clear(session, keys, "only asking", 5.0, dry_run=True)
        assert not dry.problems and sorted(dry.replies) == ["motors", "platform", "vision"], dry
        for dev, rep in dry.replies.items():
            assert rep.ok and not rep.cleared and "a clear would release it" in rep.message, (dev, rep)
            assert rep.latched_reason is not None and WORDS in rep.latched_reason, (dev, rep)
        # Declined at the prompt: nothing is cleared either.
        out = io.StringIO()
        asked: list[str] = []
        code = recover.rearm(session, keys, "declined", False, 5.0, out, lambda q: asked.append(q) or False)
        assert code == recover.FAILED and asked and "not confirmed" in out.getvalue(), out.getvalue()
        n = len(latches.motors)
        latches.wait_all(5)
        with latches._cv:
            assert latches._cv.wait_for(lambda: len(latches.motors) > n + 3, 5)
        assert all(m.status is MotorStatus.ESTOP for m in latches.motors[k:]), "a dry run or a no cleared a latch"
    finally:
        latches.close()
    t0 = time.monotonic()
    proc = subprocess.run(swab(ep, "rearm", "--reason", "patient settled", "--yes"), cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    took = time.monotonic() - t0
    text = proc.stdout + proc.stderr
    print(f"swab rearm took {took:.2f} s:\n{text}")
    assert proc.returncode == 0, text
    assert "Traceback" not in text and "stamp_ns" not in text, text
    assert "runner: fault" in text and WORDS in text, text  # what was latched and why, in words
    for dev in ("motors", "platform", "vision"):  # the survey (the clear's dry run), then the clear itself
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"{dev}: latched - "))
        assert WORDS in line, line
    for dev in ("motors", "platform", "vision"):
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"{dev}: cleared"))
        assert "nothing moved" in line and WORDS in line, line
    assert "runner: re-armed, state idle" in text, text
    watch.wait(lambda: watch.states[-1].state == S.IDLE, 10, "the runner idle after the re-arm")

    # The same stack runs a whole procedure again.
    n = len(watch.transitions())
    start_run(session, keys, "S2")
    watch.wait(lambda: len(watch.transitions()) > n and watch.transitions()[-1] in ("done", "fault", "idle"),
               180, "the second run to end")
    assert watch.transitions()[n:] == NOMINAL, (watch.transitions()[n:], watch.last_error())


def test_estop_reasons_are_words_not_payloads() -> None:
    from services.common.latch import estop_payload_words

    def words(**kw: str) -> str:
        return estop_payload_words(encode(EStop(stamp_ns=1, seq=0, **kw)))

    assert words(source="cli", reason="patient moved") == WORDS
    assert words(source="task", reason="motors did not acknowledge the stop") == \
        'task (task runner): "motors did not acknowledge the stop"'
    assert words(source="bridge-1") == "bridge-1"
    assert words(source="cli", reason='said "stop"\nnow') == 'cli (operator): "said \\"stop\\"\\nnow"'
    assert estop_payload_words(b'{"stamp_ns":1,"seq":0}') == "an undecodable e-stop message"
    assert estop_payload_words(b"\xff") == "an undecodable e-stop message"


def test_rearm_with_no_stack_says_so_in_one_line(session, keys) -> None:
    out = io.StringIO()
    code = recover.rearm(session, keys, "nothing there", True, 0.3, out, never_asked)
    assert code == recover.NO_STACK, out.getvalue()
    assert out.getvalue().count("\n") == 1 and "start it with 'swab up'" in out.getvalue(), out.getvalue()
