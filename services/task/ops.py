"""What a procedure step can wait for: a query's reply, or a condition on the inputs, with a timeout.

Steps are generators that yield these operations; the runner resumes them when the reply or the
condition arrives in its inbox; `all_of` runs several at once (a `Wait` on the first of their operations).
Everything runs on the runner's one thread, and every timeout is measured
on the runner's message clock (the newest `stamp_ns` received), so a replayed session takes exactly the
same decisions as the live one.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import msgspec


class StepFailed(Exception):
    """A step could not complete. `retryable` failures may be retried by the step itself."""

    def __init__(self, code: str, message: str, retryable: bool = False) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.retryable = retryable


@dataclass
class Query:
    """Send `msg` to the queryable at `key`; resumes with the decoded reply or raises StepFailed."""

    key: str
    msg: msgspec.Struct
    reply_type: type
    timeout_s: float = 5.0
    # Motion commands are held while the run is paused (pause finishes the current segment, then holds).
    motion: bool = False


@dataclass
class Until:
    """Resume when `check(world)` returns something other than None/False (that value is sent back)."""

    check: Callable[[Any], Any]
    timeout_s: float
    what: str
    started_ns: int | None = field(default=None)
    # The on-demand inputs (inputs.ON_DEMAND tags) this wait reads: subscribed exactly while it waits.
    feeds: frozenset[str] = field(default=frozenset())


@dataclass(eq=False)
class Publish:
    """Put `msg` on the stream `key` now (a servo setpoint) and resume at once: nothing answers a sample.

    A motion publish is dropped, not held, while the run is paused (a held setpoint would be stale when
    released); the stream's consumer stops on its own when the setpoints stop (its deadman)."""

    key: str
    msg: msgspec.Struct
    motion: bool = True


@dataclass(eq=False)
class Wait:
    """Resume when the first of `ops` completes, with `(op, value, exc)`: a reply, a met condition, or the
    failure (`StepFailed`, never thrown here) of one of them. The engine sends each query once, however
    often it is yielded again; `all_of` builds on it. Identity, not equality, names an op."""

    ops: list[Query | Until]


def feeds_of(op: Op | None) -> frozenset[str]:
    """The on-demand inputs an operation waits on (a `Wait`: those of its conditions)."""
    if isinstance(op, Until):
        return op.feeds
    if isinstance(op, Wait):
        return frozenset().union(*(o.feeds for o in op.ops if isinstance(o, Until)))
    return frozenset()


Op = Query | Until | Wait | Publish
Step = Generator[Op, Any, Any]


def all_of(*steps: Step) -> Step:
    """Run the step coroutines together (arm and stage at once); returns their results, in order.

    Each branch yields `Query`/`Until` as a step does; their waits overlap. The first branch to fail ends
    the others (their queries' replies are then ignored) and the failure goes on to the caller: the runner
    stops every device as for any failed step.
    """
    gens = list(steps)
    results: list[Any] = [None] * len(gens)
    waiting: dict[int, Query | Until] = {}

    def advance(i: int, value: Any, exc: BaseException | None) -> None:
        try:
            op = gens[i].throw(exc) if exc is not None else gens[i].send(value)
        except StopIteration as stop:
            waiting.pop(i, None)
            results[i] = stop.value
            return
        if not isinstance(op, Query | Until):
            raise TypeError(f"a branch of all_of yielded {type(op).__name__}, not a Query or an Until")
        waiting[i] = op

    try:
        for i in range(len(gens)):
            advance(i, None, None)
        while waiting:
            op, value, exc = yield Wait(list(waiting.values()))
            i = next(k for k, o in waiting.items() if o is op)
            advance(i, value, exc)
    finally:
        for g in gens:
            g.close()
    return results
