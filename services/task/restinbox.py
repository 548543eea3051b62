"""The runner's inbox: one FIFO, where a periodic state received while no step runs does not wake the dispatcher."""

from __future__ import annotations

import queue
import threading
from collections import deque
from collections.abc import Callable
from typing import Any


class RestInbox(queue.Queue[Any]):
    """What a Node and the runner use of `queue.Queue` (put_nowait, get, get_nowait, empty, qsize, full).

    Every item goes into one FIFO, in arrival order. An item for which `lazy(tag)` is true (the runner: a
    periodic state while no step runs) does not wake a blocked `get`: the dispatcher takes it at its next
    turn (at most TURN_S later) or before the next waking item (a command, an e-stop, a reply, an event,
    a liveliness change), in order. Between runs nothing is decided on a state alone: each decision is
    triggered by a waking item, and every state received before it has been applied by then, as when every
    state woke the dispatcher. At rest that is ~50 wake-ups a second fewer (each a thread switch and a GIL
    hand-over, much more than the decode). Bounded by `maxsize` (a full inbox raises queue.Full, which the
    Node counts)."""

    def __init__(self, maxsize: int = 0, lazy: Callable[[str], bool] = lambda _tag: False) -> None:
        super().__init__(maxsize)
        self.lazy = lazy
        self._items: deque[Any] = deque()
        self._wake = threading.Lock()  # held: no wake-up pending; released by a waking put
        self._wake.acquire()

    def put_nowait(self, item: Any) -> None:
        if 0 < self.maxsize <= len(self._items):
            raise queue.Full
        self._items.append(item)
        if not self.lazy(getattr(item, "tag", "")):
            try:  # noqa: SIM105 - contextlib.suppress would cost a context manager per input
                self._wake.release()
            except RuntimeError:  # a wake-up is already pending
                pass

    def put(self, item: Any, block: bool = True, timeout: float | None = None) -> None:
        self.put_nowait(item)  # never blocks: the producers are Zenoh's threads

    def get(self, block: bool = True, timeout: float | None = None) -> Any:
        if not self._items and block:
            self._wake.acquire(True, -1 if timeout is None else max(0.0, timeout))
        try:
            return self._items.popleft()
        except IndexError:
            raise queue.Empty from None

    def get_nowait(self) -> Any:
        return self.get(False)

    def qsize(self) -> int:
        return len(self._items)

    def empty(self) -> bool:
        return not self._items

    def full(self) -> bool:
        return 0 < self.maxsize <= len(self._items)
