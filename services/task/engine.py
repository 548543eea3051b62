"""The step engine: resumes one step coroutine with replies, inputs and timeouts; holds motion on pause.

Every call into step code (the coroutine itself, an `Until` condition, the encoding of a query it yields)
goes through `_guard`: whatever path resumed the step (a command, an input, a reply, a timeout), an
exception other than `StepFailed` reaches `on_bug`, which the runner turns into the same safe stop as a
fault. A bug never leaves a half-run step holding the machine.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from .ops import Op, Query, Step, StepFailed, Until
from .world import World

log = logging.getLogger(__name__)


class StepEngine:
    def __init__(self, world: World, mark: Callable[[], int], send: Callable[[Query], None],
                 on_done: Callable[[], None], on_failed: Callable[[StepFailed], None],
                 on_bug: Callable[[BaseException], None]) -> None:
        self.world = world
        self._mark = mark
        self._send = send
        self._on_done, self._on_failed, self._on_bug = on_done, on_failed, on_bug
        self.gen: Step | None = None
        self.op: Op | None = None
        self.held: Query | None = None  # a motion query held by a pause

    def start(self, make: Callable[[], Step]) -> None:
        self.cancel()
        try:
            gen = make()
        except Exception as exc:
            self._on_bug(exc)
            return
        self.gen = gen
        self.resume(None, None)

    def cancel(self) -> None:
        """Forget the running step (its queries' replies are then ignored)."""
        self.gen, self.op, self.held = None, None, None

    def resume(self, value: Any, exc: BaseException | None) -> None:
        """Send `value` (or throw `exc`) into the step, then run it until it blocks on an operation."""
        gen = self.gen
        while gen is not None and gen is self.gen:
            try:
                op = gen.throw(exc) if exc is not None else gen.send(value)
            except StopIteration:
                self.gen, self.op = None, None
                self._on_done()
                return
            except StepFailed as f:
                self.gen, self.op = None, None
                self._on_failed(f)
                return
            except Exception as e:
                self._bug(e)
                return
            value, exc = None, None
            self.op = op
            if isinstance(op, Query):
                if op.motion and self.world.paused:
                    self.held = op
                    return
                self._guard(self._send, op)
                return
            if not isinstance(op, Until):
                self._bug(TypeError(f"a step yielded {type(op).__name__}, not a Query or an Until"))
                return
            # The wait starts at the mark: the deterministic "now" of the steps (see moves.mark), so a replay
            # times it out on the same input. The runner keeps the mark from going stale: an operator's
            # command or a fault moves it to its own stamp (Runner.advance_mark).
            op.started_ns = self._mark()
            ok, got = self._guard(op.check, self.world)
            if not ok or got is None or got is False:
                return
            self.op = None
            value = got

    def poll(self) -> None:
        """Re-check a waiting `Until` (after any input): resume on success, throw on its timeout."""
        op = self.op
        if not isinstance(op, Until) or self.gen is None:
            return
        ok, got = self._guard(op.check, self.world)
        if not ok:
            return
        if got is not None and got is not False:
            self.op = None
            self.resume(got, None)
            return
        assert op.started_ns is not None
        waited = self.world.age_s(op.started_ns)
        if waited > op.timeout_s:
            self.op = None
            self.resume(None, StepFailed("timeout", f"{op.what}: not within {op.timeout_s:.1f} s "
                                                    f"(waited {waited:.1f} s on the message clock)", True))

    def deliver(self, q: Query, value: Any, exc: StepFailed | None) -> None:
        """A reply (or its failure) to `q`: resumes the step only if it still waits for exactly `q`."""
        if self.op is q:
            self.op = None
            self.resume(value, exc)

    def release(self) -> None:
        """Resume after a pause: send the held motion query."""
        q, self.held = self.held, None
        if q is not None and q is self.op:
            self._guard(self._send, q)

    @property
    def waiting_for(self) -> Op | None:
        return self.op

    def _guard(self, fn: Callable[..., Any], *args: Any) -> tuple[bool, Any]:
        try:
            return True, fn(*args)
        except Exception as e:
            self._bug(e)
            return False, None

    def _bug(self, e: BaseException) -> None:
        log.error("step code failed: %r", e, exc_info=e)
        self.cancel()
        self._on_bug(e)
