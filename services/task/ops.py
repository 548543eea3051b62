"""What a procedure step can wait for: a query's reply, or a condition on the inputs, with a timeout.

Steps are generators that yield these operations; the runner resumes them when the reply or the
condition arrives in its inbox. Everything runs on the runner's one thread, and every timeout is measured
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


Op = Query | Until
Step = Generator[Op, Any, Any]
