"""`swab estop` over Zenoh: the e-stop is repeated, so a device cut off at the first sample still latches."""

from __future__ import annotations

import queue
import threading
import time

import zenoh

from services.common.keys import Keys
from services.common.messages import decode
from services.interfaces.safety import EStop
from services.task import cli


def test_estop_reaches_a_subscriber_that_appears_300_ms_later(endpoint: str, session: zenoh.Session, keys: Keys):
    first: queue.Queue[EStop] = queue.Queue()
    late: queue.Queue[EStop] = queue.Queue()
    early = session.declare_subscriber(keys.safety_estop, lambda s: first.put(decode(s.payload.to_bytes(), EStop)))
    rc: list[int] = []
    th = threading.Thread(target=lambda: rc.append(cli.main(["estop", "--connect", endpoint, "--reason", "test"])))
    th.start()
    sub = None
    try:
        got = first.get(timeout=10.0)  # the CLI is publishing
        t0 = time.monotonic()
        # The scenario itself, not a synchronisation: a device that reconnects 0.3 s after the first e-stop.
        time.sleep(0.3)
        sub = session.declare_subscriber(keys.safety_estop, lambda s: late.put(decode(s.payload.to_bytes(), EStop)))
        ev = late.get(timeout=2.0)
        assert ev.source == "cli" and ev.reason == "test" and ev.seq > got.seq
        assert time.monotonic() - t0 < 1.2
        th.join(10.0)
        assert rc == [0]
        n = 1 + first.qsize()
        assert 20 <= n <= 60, n  # every 20 ms for about 1 s
    finally:
        th.join(10.0)
        early.undeclare()
        if sub is not None:
            sub.undeclare()
