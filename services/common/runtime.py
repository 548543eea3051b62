"""Process life cycle shared by every service: signals set one stop event, and shutdown is explicit."""

from __future__ import annotations

import logging
import os
import signal
import threading
from types import FrameType

log = logging.getLogger(__name__)


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set `stop`; the service loop then leaves and its `finally` closes the bus."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    watch_parent(stop)


def watch_parent(stop: threading.Event) -> None:
    """A service started by a launcher stops when the launcher dies, even by SIGKILL: no orphans.

    The launcher passes its pid in SWAB_PARENT_PID; when this process is re-parented, the launcher is gone.
    """
    parent = os.environ.get("SWAB_PARENT_PID")
    if not parent or not parent.isdigit():
        return
    pid = int(parent)

    def run() -> None:
        while not stop.wait(0.5):
            if os.getppid() != pid:
                log.error("launcher (pid %d) is gone: stopping", pid)
                stop.set()

    threading.Thread(target=run, name="watch-parent", daemon=True).start()
