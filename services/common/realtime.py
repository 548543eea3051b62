"""Real-time scheduling of the safety-critical processes, so a busy computer cannot starve the deadmen.

Measured on a 2-core machine with a CPU hog per core (docs/timing.md, `bench/jitter.py --rt`): with
plain scheduling the 20 ms heartbeats arrive up to 0.57 s apart, so every 0.1 s deadman trips; with the
sender, the receivers and the router at SCHED_RR/FIFO the worst gap is 39 ms. So the processes whose
timing the safety chain depends on run at a real-time priority, set by each process for itself at
start-up, before any Zenoh session exists (threads inherit the policy of the thread that creates them,
Zenoh's runtime threads included). Everything else is explicitly reset to normal scheduling, so a child
of a real-time parent (a test runner, `swab up`) never inherits a priority it should not have.

The kernel's real-time throttling (`sched_rt_runtime_us`, 95 % by default) still leaves the rest of the
machine 5 % of every second even if a real-time process spun; SCHED_RR shares a core between equals.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger(__name__)

# Priorities (1..99, higher first). The router forwards every heartbeat and stop, so it goes first; then
# the commanding task runner, whose heartbeat every deadman waits on (a light process: ~7 % of a core);
# then the actuator services' control loops; then the simulator, which plays the stage controller and its
# link timeout in the sim profile.
# Services not listed (kinematics, vision, monitor, recorder: CPU-heavy, no deadline of their own) run
# at normal priority and can never delay the ones listed.
PRIORITIES: dict[str, int] = {"router": 30, "task": 25, "motors": 20, "platform": 20, "sim": 10}
ENV = "SWAB_RT_PRIORITY"  # overrides the table for one process: 0 means normal scheduling
SWITCH_INTERVAL_S = 0.001
DISABLE_ENV = "SWAB_NO_REALTIME"  # set to 1 to run everything at normal priority (e.g. on a laptop)


def priority_for(name: str) -> int:
    env = os.environ.get(ENV, "")
    if env.strip():
        try:
            return max(0, min(99, int(env)))
        except ValueError:
            log.warning("%s=%r is not an integer: using the table", ENV, env)
    return PRIORITIES.get(name, 0)


def apply(name: str, threads: str = "all") -> int:
    """Set this process's scheduling for the role `name`; returns the real-time priority in force (0: none).

    `threads="all"`: every thread of the process; `"calling"`: only the calling one (and its future children).

    Failing to get a real-time priority (no CAP_SYS_NICE) is logged once, loudly: the timing margins in
    docs/timing.md assume it, so on an oversubscribed machine deadmen may then trip (a safe but spurious
    stop).
    """
    if not hasattr(os, "sched_setscheduler"):
        return 0
    prio = 0 if os.environ.get(DISABLE_ENV) == "1" else priority_for(name)
    policy, param = (os.SCHED_RR, os.sched_param(prio)) if prio > 0 else (os.SCHED_OTHER, os.sched_param(0))
    try:
        # Threads that exist already (BLAS pools started at import) too; later ones inherit from their creator.
        for tid in (_threads() if threads == "all" else [0]):
            os.sched_setscheduler(tid, policy, param)
    except OSError as exc:
        if prio > 0:
            log.warning("%s: cannot run at real-time priority %d (%s): timing margins assume it "
                        "(docs/timing.md); running at normal priority", name, prio, exc)
        return 0
    if prio > 0:
        if threads == "all":
            # A real-time thread must also get the GIL promptly: with the default 5 ms switch interval a busy
            # worker thread delayed the motors' control thread by p99 270 ms, with 1 ms by 45 ms (measured).
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        log.info("%s: real-time scheduling SCHED_RR priority %d", name, prio)
    return prio


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def normal() -> None:
    """Reset this process to normal scheduling (for helpers that must not compete with the control loops)."""
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError as exc:
            log.debug("cannot reset scheduling: %s", exc)


@contextmanager
def elevated(name: str) -> Iterator[int]:
    """Only the calling thread, and the threads it creates meanwhile, at `name`'s priority.

    Zenoh starts its runtime threads (network I/O, routing) with the first session of a process and shares
    them between sessions, so opening the first session (e.g. an embedded router) inside this block puts
    the process's Zenoh traffic at real-time priority while its Python threads stay normal: what `swab up`,
    the demo and the test runner want for their in-process router.
    """
    prio = apply(name, threads="calling")
    try:
        yield prio
    finally:
        if prio:
            normal()
