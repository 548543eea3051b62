"""Supervision for `swab up`: a service that dies is restarted with exponential back-off, up to a limit."""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

from services.common.launch import describe_exit

if TYPE_CHECKING:
    from .launcher import Stack

log = logging.getLogger(__name__)

# A killed process's token goes when its socket closes; a frozen one's after the 1 s lease. A restart waits up
# to this long past its back-off for the old token to go, so the old and the new token never overlap.
TOKEN_GONE_S = 2.0
# The supervisor also wakes this often on its own, in case a wake-up was missed.
TICK_S = 1.0


@dataclass(frozen=True)
class RestartPolicy:
    initial_s: float = 0.5
    max_s: float = 8.0
    limit: int = 5
    window_s: float = 60.0

    def delay_s(self, n: int) -> float:
        """The back-off before restart number `n` (1-based) of the current window: doubling, capped."""
        return min(self.max_s, self.initial_s * 2.0 ** max(0, n - 1))


class Phase(StrEnum):
    UP = "up"  # running (its token may still be missing: the status line says DOWN then)
    WAITING = "waiting"  # dead, back-off running
    STARTING = "starting"  # restarted, its token not seen yet
    FAILED = "failed"  # over the restart limit: the stack stops


@dataclass
class Record:
    """One service's supervision state."""

    phase: Phase = Phase.UP
    restarts: collections.deque[float] = field(default_factory=collections.deque)  # restart times in the window
    total: int = 0
    cause: str | None = None  # how it last died
    due: float = math.inf  # WAITING: respawn at; STARTING: give up waiting for its token at


class Supervisor:
    """A thread that restarts dead services of a started `Stack`, and calls `on_failure` once when it gives up.

    It runs under the stack's condition variable, woken by a process exit (the stack's reaper threads), a
    token change, or a due back-off. Restarted actuators start disabled (their services guarantee it), so a
    restart never moves anything; the task runner faults on the lost token and waits for a re-arm.
    """

    def __init__(self, stack: Stack, policy: RestartPolicy, on_failure: Callable[[str], None],
                 start_timeout_s: float, tail_lines: int = 15) -> None:
        self.stack = stack
        self.policy = policy
        self.on_failure = on_failure
        self.start_timeout_s = start_timeout_s
        self.tail_lines = tail_lines
        self.records = {n: Record() for n in stack.names}
        self.failure: str | None = None
        self._thread = threading.Thread(target=self._run, name="supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float = 5.0) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def status(self, name: str) -> str:
        """`up`, `DOWN`, `up (2 restarts, last killed by SIGKILL)`, `RESTARTING (...)`, `STARTING (...)`, `FAILED`."""
        rec = self.records.get(name)
        alive = name in self.stack.alive
        if rec is None or (rec.total == 0 and rec.phase == Phase.UP):
            return "up" if alive else "DOWN"
        if rec.phase == Phase.WAITING:
            return f"RESTARTING ({rec.cause}; restart {rec.total + 1} due)"
        if rec.phase == Phase.STARTING:
            return f"STARTING (restart {rec.total}, after it was {rec.cause})"
        plural = "s" if rec.total != 1 else ""
        if rec.phase == Phase.FAILED:
            return f"FAILED ({rec.cause} after {rec.total} restart{plural})"
        return f"{'up' if alive else 'DOWN'} ({rec.total} restart{plural}, last {rec.cause})"

    # --- the loop (under the stack's condition variable) -------------------------------------------------
    def _run(self) -> None:
        cv = self.stack.cv
        with cv:
            while not self.stack.stopping and self.failure is None:
                now = time.monotonic()
                for name, rec in self.records.items():
                    self._step(name, rec, now)
                    if self.failure is not None:
                        break
                else:
                    cv.wait(self._wake_in(time.monotonic()))
        if self.failure is not None:
            self.on_failure(self.failure)

    def _wake_in(self, now: float) -> float:
        dues = [r.due + (TOKEN_GONE_S if r.due <= now else 0.0)
                for r in self.records.values() if r.phase in (Phase.WAITING, Phase.STARTING)]
        return max(0.01, min([TICK_S, *(d - now for d in dues)]))

    def _step(self, name: str, rec: Record, now: float) -> None:
        sp = self.stack.procs[name]
        if rec.phase in (Phase.UP, Phase.STARTING):
            if not sp.alive():
                self._died(name, rec, now)
            elif rec.phase == Phase.STARTING and name in self.stack.alive:
                rec.phase, rec.due = Phase.UP, math.inf
                log.warning("service %s is up again (pid %d) after restart %d (it was %s)", name, sp.proc.pid,
                            rec.total, rec.cause)
            elif rec.phase == Phase.STARTING and now >= rec.due:
                # Counted as a death on the next pass, with its cause: killed by us.
                log.error("service %s (pid %d) not alive within %.0f s of its restart: killing it", name,
                          sp.proc.pid, self.start_timeout_s)
                rec.due = math.inf
                sp.proc.kill()
        elif rec.phase == Phase.WAITING and now >= rec.due:
            old_token = name in self.stack.alive
            if old_token and now < rec.due + TOKEN_GONE_S:
                return  # the dead process's token has not gone yet
            if old_token:
                log.warning("service %s: the dead process's token is still there %.1f s after its back-off; "
                            "restarting anyway", name, TOKEN_GONE_S)
            rec.restarts.append(now)
            rec.total += 1
            self.stack.spawn(name, header=f"swab up: restart {rec.total} of {name} (it was {rec.cause})")
            rec.phase, rec.due = Phase.STARTING, now + self.start_timeout_s

    def _died(self, name: str, rec: Record, now: float) -> None:
        sp = self.stack.procs[name]
        rec.cause = describe_exit(sp.proc.returncode)
        up_s = now - sp.started_at
        while rec.restarts and rec.restarts[0] < now - self.policy.window_s:
            rec.restarts.popleft()
        n = len(rec.restarts) + 1
        tail = sp.tail(self.tail_lines)
        if n > self.policy.limit:
            rec.phase, rec.due = Phase.FAILED, math.inf
            self.failure = (
                f"service {name} (pid {sp.proc.pid}) {rec.cause} after {up_s:.1f} s up, "
                f"with {len(rec.restarts)} restart(s) within the last {self.policy.window_s:.0f} s "
                f"(limit {self.policy.limit}): giving up, stopping the stack. Its log ({sp.log_path}) ends:\n{tail}")
            return  # on_failure reports it
        delay = self.policy.delay_s(n)
        rec.phase, rec.due = Phase.WAITING, now + delay
        log.error("service %s (pid %d) %s after %.1f s up: restarting it in %.1f s (restart %d of at most %d "
                  "within %.0f s); its log (%s) ends:\n%s", name, sp.proc.pid, rec.cause, up_s, delay, n,
                  self.policy.limit, self.policy.window_s, sp.log_path, tail)
