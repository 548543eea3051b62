"""Process life cycle shared by every service: signals set one stop event, and shutdown is explicit."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType

from services.common.rate import RateTimer

log = logging.getLogger(__name__)

JOIN_S = 5.0  # how long a stopping service waits for its control thread (it ends within a cycle or two)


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


@contextlib.contextmanager
def control_thread(name: str, loop: Callable[[threading.Event], None], stop: threading.Event) -> Iterator[None]:
    """`loop(stop)` on its own thread for the body of the `with`; leaving it sets `stop` and joins the thread."""
    thread = threading.Thread(target=loop, args=(stop,), name=name, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=JOIN_S)


def run_paced(rate_hz: float, stop: threading.Event, cycle: Callable[[int], None], final: Callable[[], None],
              logger: logging.Logger = log) -> None:
    """An actuator's control loop: `cycle(overruns)` at `rate_hz` until `stop`. However it ends, `stop` is
    then set (the service's other threads end with it) and `final()` brings the device to rest; a failing
    `final` is logged, never raised."""
    timer = RateTimer(rate_hz, stop)
    try:
        while timer.wait():
            cycle(timer.overruns)
    finally:
        stop.set()
        try:
            final()
        except Exception as exc:
            logger.error("final stop failed: %s", exc)
        logger.info("control loop stopped (%d overruns)", timer.overruns)


class ThrottledLog:
    """Counts repeated failures and logs at most one line per `period_s`, with the count so far."""

    def __init__(self, logger: logging.Logger, what: str, period_s: float = 1.0, level: int = logging.ERROR) -> None:
        self.logger, self.what, self.period_s, self.level = logger, what, period_s, level
        self.count = 0
        self._last = float("-inf")

    def __call__(self, exc: object) -> None:
        import time

        self.count += 1
        now = time.monotonic()
        if now - self._last >= self.period_s:
            self.logger.log(self.level, "%s (%d so far): %s", self.what, self.count, exc)
            self._last = now
