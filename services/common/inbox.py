"""A service thread's side of its node's inbox: items routed by tag, and what a full inbox dropped, logged."""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable, Mapping
from typing import Any

from services.common.bus import Node
from services.common.runtime import ThrottledLog


class Inbox:
    """Routes `node.inbox` items to a handler per tag; counts the ones it drops at a full inbox in one
    throttled log line ("inbox full: messages dropped (N so far): ...")."""

    def __init__(self, node: Node, routes: Mapping[str, Callable[[Any], None]], logger: logging.Logger) -> None:
        self.node = node
        self.routes = routes
        self._dropped = ThrottledLog(logger, "inbox full: messages dropped")
        self._seen = 0

    def pump(self, timeout_s: float = 0.0, limit: int | None = None) -> int:
        """Route what is waiting (at most `limit` items), after waiting up to `timeout_s` for the first one;
        returns how many were routed."""
        n = 0
        try:
            item = self.node.inbox.get(timeout=timeout_s) if timeout_s > 0 else self.node.inbox.get_nowait()
            while True:
                handler = self.routes.get(item.tag)
                if handler is not None:
                    handler(item.item)
                n += 1
                if limit is not None and n >= limit:
                    break
                item = self.node.inbox.get_nowait()
        except queue.Empty:
            pass
        dropped = self.node.dropped
        if dropped != self._seen:
            self._dropped(f"{dropped - self._seen} more ({dropped} in all)")
            self._seen = dropped
        return n
