"""The safety inputs every actuator service declares: the e-stop latch flag, heartbeats and client tokens."""

from __future__ import annotations

import logging
import threading

import zenoh

from services.common.bus import Node
from services.common.deadman import Deadman
from services.common.latch import estop_payload_words
from services.common.messages import CodecError, decode
from services.common.runtime import ThrottledLog
from services.interfaces.safety import Heartbeat

log = logging.getLogger(__name__)

MAX_HEARTBEAT_BYTES = 1_024  # a Heartbeat is ~80 bytes; anything far larger is not one
MAX_ESTOP_BYTES = 512  # what is kept of an e-stop sample to name its source
ALIVE = "alive"  # the inbox tag of liveliness samples


def estop_source(payload: bytes) -> str:
    """Who sent the e-stop and why, in words (`cli (operator): "patient moved"`); any sample is an e-stop."""
    return estop_payload_words(payload)


class SafetyInputs:
    """E-stop, heartbeats and liveliness tokens of one actuator service, feeding its `Deadman`.

    Two raw Zenoh callbacks that never wait behind the inbox: the e-stop only records its receive time and
    payload (the service's own loop takes it at its next cycle and acts), and the heartbeat is decoded
    (bounded) and stamps the deadman with its receive time, so a flood ahead of it in the inbox cannot
    stop a live client's motion. Liveliness samples go through the inbox (tag `alive`): the service's
    thread passes them to `on_token`.
    """

    def __init__(self, node: Node, deadman_s: float, logger: logging.Logger = log,
                 cycle_s: float | None = None) -> None:
        self.node = node
        # `cycle_s`: the control cycle that checks the deadman (its stall correction; None for none).
        self.deadman = Deadman(deadman_s, cycle_s=cycle_s)
        self._alive_prefix = node.keys.alive("")
        self._lock = threading.Lock()
        self._estop: tuple[int, bytes] | None = None
        # Its own lock: an e-stop must never wait while a bad heartbeat's log line is written.
        self._bad_beat_lock = threading.Lock()
        self._bad_beat = ThrottledLog(logger, "bad heartbeat ignored", level=logging.WARNING)

    def declare(self) -> None:
        k = self.node.keys
        # E-stop first, and raw: it must not wait behind the inbox. It only sets a flag.
        self.node.on_sample(k.safety_estop, self.on_estop)
        self.node.on_sample(k.safety_heartbeat, self.on_heartbeat)
        self.node.watch_alive(k.alive_all, ALIVE)

    # --- Zenoh threads ----------------------------------------------------------------------------
    def on_estop(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._estop = (self.node.clock.now_ns(), sample.payload.to_bytes()[:MAX_ESTOP_BYTES])

    def on_heartbeat(self, sample: zenoh.Sample) -> None:
        """Decode (bounded) and stamp the deadman: microseconds, on a Zenoh thread; never raises."""
        try:
            size = len(sample.payload)
            if size > MAX_HEARTBEAT_BYTES:
                self._bad_heartbeat(f"{size} bytes, limit {MAX_HEARTBEAT_BYTES}")
                return
            hb = decode(sample.payload.to_bytes(), Heartbeat)
        except CodecError as exc:
            self._bad_heartbeat(exc)
            return
        except Exception as exc:  # exceptions in Zenoh callbacks are only printed: log them here
            self._bad_heartbeat(f"{type(exc).__name__}: {exc}")
            return
        self.deadman.beat(hb.client)

    def _bad_heartbeat(self, why: object) -> None:
        with self._bad_beat_lock:
            self._bad_beat(why)

    # --- the service's threads --------------------------------------------------------------------
    def take_estop(self) -> tuple[int, str] | None:
        """The e-stop received since the last call: (receive time ns, source text), or None."""
        if self._estop is None:  # the common case, without the lock
            return None
        with self._lock:
            got, self._estop = self._estop, None
        return None if got is None else (got[0], estop_source(got[1]))

    def on_token(self, sample: zenoh.Sample) -> None:
        """A liveliness sample from the inbox: a client's token appeared or went away."""
        client = str(sample.key_expr).removeprefix(self._alive_prefix)
        self.deadman.token(client, sample.kind == zenoh.SampleKind.PUT)

    def client_alive(self, client: str, timeout_s: float = 0.5) -> bool:
        """Does `client` hold its liveliness token? Asks the network when no sample said so yet (blocks up
        to `timeout_s`: call it where a wait is acceptable, never on a control thread)."""
        if self.deadman.is_alive(client):
            return True
        # The token may exist before its liveliness sample reached us: ask the network directly.
        replies = self.node.session.liveliness().get(self.node.keys.alive(client), timeout=timeout_s)
        found = any(r.ok is not None for r in replies)
        if found:
            self.deadman.token(client, True)
        return found
