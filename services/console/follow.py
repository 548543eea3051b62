"""Following a run on task/state until it ends; its outcome in the ledger's words."""

from __future__ import annotations

import queue
import time

import zenoh

from services.common.keys import Keys
from services.common.messages import decode
from services.interfaces.task import TaskState, TaskStateName

from .progress import RunDisplay

TERMINAL = {TaskStateName.DONE, TaskStateName.FAULT, TaskStateName.IDLE}
# The ledger's outcome of a run that ended in this state (services/task/records.py): one vocabulary for
# `swab run`, `swab follow`, the demo and `swab ledger`.
OUTCOME = {TaskStateName.DONE: "success", TaskStateName.FAULT: "fault", TaskStateName.IDLE: "aborted"}


def ended(st: TaskState) -> bool:
    return st.state in TERMINAL and st.step != 1


def outcome(st: TaskState) -> str:
    return OUTCOME.get(st.state, st.state.value) if ended(st) else "running"


def summary(st: TaskState) -> str:
    return (f"run {st.run_id}: {outcome(st)} in {st.elapsed_s:.1f} s"
            f"{' - ' + st.last_error if st.last_error and st.state != TaskStateName.DONE else ''}")


def follow(session: zenoh.Session, keys: Keys, run_id: str | None, timeout_s: float,
           display: RunDisplay | None = None) -> TaskState | None:
    """Show the run's progress until it ends; its last state, or None at the timeout. Ctrl-C raises
    KeyboardInterrupt here, with the subscriber undeclared: the run itself goes on."""
    q: queue.Queue[TaskState] = queue.Queue()

    def on_state(s: zenoh.Sample) -> None:
        try:
            q.put(decode(s.payload.to_bytes(), TaskState))
        except Exception:
            return

    sub = session.declare_subscriber(keys.task_state, on_state)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            try:
                # A short wait: a pending Ctrl-C is raised as soon as the wait returns.
                st = q.get(timeout=0.2)
            except queue.Empty:
                continue
            if run_id is not None and st.run_id != run_id:
                continue
            if display is not None:
                display.update(st)
            if ended(st):
                return st
        return None
    finally:
        sub.undeclare()
