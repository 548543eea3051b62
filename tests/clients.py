"""A commanding client for tests: its liveliness token and a 20 ms heartbeat thread, as the task runner's."""

from __future__ import annotations

import threading
import time

import zenoh

from services.common.keys import Keys
from services.common.messages import encode
from services.interfaces.safety import Heartbeat


class Heartbeats:
    """Beats `Heartbeat{client}` every 20 ms until `silence()`; declares `<prefix>/alive/<client>` unless told not."""

    def __init__(self, session: zenoh.Session, keys: Keys, client: str, token: bool = True) -> None:
        self.token = session.liveliness().declare_token(keys.alive(client)) if token else None
        self.pub = session.declare_publisher(keys.safety_heartbeat)
        self.client = client
        self.quiet = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        n = 0
        while not self.quiet.is_set():
            self.pub.put(encode(Heartbeat(stamp_ns=time.time_ns(), seq=n, client=self.client)))
            n += 1
            self.quiet.wait(0.02)

    def silence(self) -> None:
        self.quiet.set()
        self.thread.join()

    def close(self) -> None:
        if self.pub is None:
            return
        self.silence()
        self.pub.undeclare()
        self.pub = None  # type: ignore[assignment]
        if self.token is not None:
            self.token.undeclare()
