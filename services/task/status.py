"""What the runner tells the world: `task/state` (on change and at 2 Hz) and `task/events`."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import msgspec

from services.common.keys import Keys
from services.interfaces.task import TaskEvent, TaskEventKind, TaskState
from services.interfaces.task import TaskStateName as S

from .machine import SEQUENCE

if TYPE_CHECKING:
    from .runner import Runner

Publish = Callable[[str, msgspec.Struct], None]


class StatusPublisher:
    def __init__(self, keys: Keys, publish: Publish, seq: Callable[[str], int], now_ns: Callable[[], int],
                 run_id: Callable[[], str | None]) -> None:
        self.keys, self._publish, self._seq, self._now, self._run_id = keys, publish, seq, now_ns, run_id
        self.dirty = True
        self._held: list[TaskEvent] | None = None  # events held while a reply resumes the step (`hold`)

    def hold(self) -> None:
        """Hold the events noted from now until `flush`, in order (stamped and numbered when noted)."""
        self._held = []

    def flush(self) -> None:
        held, self._held = self._held or [], None
        for ev in held:
            self._publish(self.keys.task_events, ev)

    def note(self, kind: TaskEventKind, dest: S | None = None, trigger: str = "", reason: str = "",
             key: str = "", request: str = "", reply: str = "", source: S | None = None) -> None:
        ev = TaskEvent(stamp_ns=self._now(), seq=self._seq(self.keys.task_events), kind=kind, run_id=self._run_id(),
                       source=source, dest=dest, trigger=trigger[:1024], reason=reason[:1024], key=key[:1024],
                       request=request, reply=reply)
        if self._held is not None:
            self._held.append(ev)
        else:
            self._publish(self.keys.task_events, ev)

    def publish_state(self, state: TaskState) -> None:
        self.dirty = False
        self._publish(self.keys.task_state, state)


def status_snapshot(rn: Runner) -> TaskState:
    """The runner's state as `task/state` carries it."""
    st, ctx = rn.state, rn.ctx
    n = len(SEQUENCE)
    i = SEQUENCE.index(st) + 1 if st in SEQUENCE else (n if st == S.DONE else 0)
    elapsed = rn.world.age_s(rn.run_start_ns) if ctx.run_id else 0.0
    stock = rn.inventory.stock()
    return TaskState(
        stamp_ns=rn.world.now_ns(), seq=rn.node.seq(rn.keys.task_state), state=st, step=i, n_steps=n,
        progress=i / n if st != S.DONE else 1.0, run_id=ctx.run_id, sample_id=ctx.sample_id,
        patient_ref=ctx.patient_ref, elapsed_s=min(max(elapsed, 0.0), 86_400.0), paused=rn.world.paused,
        waiting_confirm=ctx.gate.waiting, phase=ctx.phase[:1024],
        last_error=rn.last_error[:1024] if rn.last_error else None, swab_in_mouth=ctx.may_be_in_mouth(),
        slots_full=stock.slots_full, tubes_free=stock.tubes_free,
    )
