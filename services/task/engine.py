"""The step engine: resumes one step coroutine with replies, inputs and timeouts; holds motion on pause.

A step waits on one operation at a time, or on a `Wait` (several at once: `ops.all_of`, arm and stage moving
together), which resumes it with the first of them to complete.

Every call into step code (the coroutine itself, an `Until` condition, the encoding of a query it yields)
goes through `_guard`: whatever path resumed the step (a command, an input, a reply, a timeout), an
exception other than `StepFailed` reaches `on_bug`, which the runner turns into the same safe stop as a
fault. A bug never leaves a half-run step holding the machine.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from .ops import Op, Publish, Query, Step, StepFailed, Until, Wait, feeds_of
from .world import World

log = logging.getLogger(__name__)


class StepEngine:
    def __init__(self, world: World, mark: Callable[[], int], send: Callable[[Query], None],
                 on_done: Callable[[], None], on_failed: Callable[[StepFailed], None],
                 on_bug: Callable[[BaseException], None],
                 on_feeds: Callable[[frozenset[str]], None] = lambda _f: None,
                 publish: Callable[[Publish], None] | None = None) -> None:
        self.world = world
        self._mark = mark
        self._send = send
        self._on_done, self._on_failed, self._on_bug = on_done, on_failed, on_bug
        self.gen: Step | None = None
        self.op: Op | None = None
        self._held: list[Query] = []  # motion queries held by a pause
        self._sent: list[Query] = []  # the queries of a `Wait` sent and not answered yet (by identity)
        # The on-demand inputs the current operation reads (`Until.feeds`), told to `on_feeds` whenever that
        # changes: after every resumption (so a wait followed at once by another keeps its subscription) and
        # at every cancel (a transition, a failure, a stop, an e-stop, a fault, a bug: always released).
        self._on_feeds, self.feeds = on_feeds, frozenset[str]()
        self._publish = publish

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
        self.gen, self.op, self._held, self._sent = None, None, [], []
        self._sync_feeds()

    def _sync_feeds(self) -> None:
        feeds = feeds_of(self.op) if self.gen is not None else frozenset[str]()
        if feeds != self.feeds:
            self.feeds = feeds
            self._on_feeds(feeds)

    def resume(self, value: Any, exc: BaseException | None) -> None:
        """Send `value` (or throw `exc`) into the step, then run it until it blocks on an operation."""
        try:
            self._resume(value, exc)
        finally:
            self._sync_feeds()

    def _resume(self, value: Any, exc: BaseException | None) -> None:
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
            if isinstance(op, Publish):
                # A sample: sent now (or dropped while paused), and the step goes on at once.
                if self._publish is None:
                    self._bug(RuntimeError(f"a step published on {op.key} but the engine has no publisher"))
                    return
                if not (op.motion and self.world.paused):
                    ok, _ = self._guard(self._publish, op)
                    if not ok:
                        return
                continue
            self.op = op
            if isinstance(op, Query):
                self._send_or_hold(op)
                return
            if isinstance(op, Wait):
                if not self._start_wait(op):
                    return
                ok, got = self._first_met(op)
                if not ok or got is None:
                    return
                self.op = None
                value = got
                continue
            if not isinstance(op, Until):
                self._bug(TypeError(f"a step yielded {type(op).__name__}, not a Query, an Until or a Wait"))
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

    def _send_or_hold(self, q: Query) -> bool:
        """Send `q`, or hold it while paused (a motion); False when sending it hit a bug."""
        if q.motion and self.world.paused:
            self._held.append(q)
            return True
        ok, _ = self._guard(self._send, q)
        return ok

    def _start_wait(self, w: Wait) -> bool:
        """Send the queries of `w` not sent yet; start the clock of its new conditions (at the mark)."""
        for o in w.ops:
            if isinstance(o, Query):
                if not any(o is q for q in self._sent):
                    self._sent.append(o)
                    if not self._send_or_hold(o):
                        return False
            elif o.started_ns is None:
                o.started_ns = self._mark()
        return True

    def _first_met(self, w: Wait) -> tuple[bool, tuple[Any, Any, StepFailed | None] | None]:
        """The first condition of `w` met or timed out, as the `(op, value, exc)` that resumes it."""
        for o in w.ops:
            if not isinstance(o, Until):
                continue
            ok, got = self._guard(o.check, self.world)
            if not ok:
                return False, None
            if got is not None and got is not False:
                return True, (o, got, None)
            timed_out = self._timed_out(o)
            if timed_out is not None:
                return True, (o, None, timed_out)
        return True, None

    def _timed_out(self, op: Until) -> StepFailed | None:
        assert op.started_ns is not None
        waited = self.world.age_s(op.started_ns)
        if waited > op.timeout_s:
            return StepFailed("timeout", f"{op.what}: not within {op.timeout_s:.1f} s "
                                         f"(waited {waited:.1f} s on the message clock)", True)
        return None

    def poll(self) -> None:
        """Re-check a waiting `Until` (after any input): resume on success, throw on its timeout."""
        op = self.op
        if self.gen is None:
            return
        if isinstance(op, Wait):
            ok, met = self._first_met(op)
            if ok and met is not None:
                self.op = None
                self.resume(met, None)
            return
        if not isinstance(op, Until):
            return
        ok, got = self._guard(op.check, self.world)
        if not ok:
            return
        if got is not None and got is not False:
            self.op = None
            self.resume(got, None)
            return
        timed_out = self._timed_out(op)
        if timed_out is not None:
            self.op = None
            self.resume(None, timed_out)

    def deliver(self, q: Query, value: Any, exc: StepFailed | None) -> None:
        """A reply (or its failure) to `q`: resumes the step only if it still waits for exactly `q`."""
        if self.op is q:
            self.op = None
            self.resume(value, exc)
        elif isinstance(self.op, Wait) and any(o is q for o in self.op.ops):
            self._sent = [s for s in self._sent if s is not q]
            self.op = None
            self.resume((q, value, exc), None)

    def release(self) -> None:
        """Resume after a pause: send the held motion queries the step still waits for."""
        held, self._held = self._held, []
        op = self.op
        for q in held:
            if q is op or (isinstance(op, Wait) and any(o is q for o in op.ops)):
                self._guard(self._send, q)

    @property
    def waiting_for(self) -> Op | None:
        return self.op

    @property
    def held(self) -> Query | None:
        """The first motion query a pause holds (None: nothing held)."""
        return self._held[0] if self._held else None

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
