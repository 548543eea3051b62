"""The child processes of bench/tls.py: the `motors` peer, and the router variants without the ACL or the audit.

  python bench/tls_roles.py --peer ENDPOINT --pki DIR [--insecure]   `motors`: answers pings, runs publishing jobs
  python bench/tls_roles.py --router no-acl|no-audit ROUTER-ARGS...  services.stack.router's cli, minus a part
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common import tls  # noqa: E402
from services.common.bus import BusConfig, open_session, publisher_options, zenoh_config  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.rate import RateTimer  # noqa: E402
from services.common.runtime import stop_on_signals  # noqa: E402

PREFIX = "tlsbench"
KEYS = Keys(PREFIX)
CMD, STATE = KEYS.motors_cmd, KEYS.motors_state
ROUTER_CONFIG = ROOT / "configs/zenoh/router.json5"
PAYLOAD_B = 1024
PONG = b"ok"
HEADER = struct.Struct("<qq")  # seq, CLOCK_MONOTONIC ns at the put


# --- the bench-only router variants -----------------------------------------------------------------------
class _NoAudit:
    def start(self) -> None:
        return None


def run_router(variant: str, argv: list[str]) -> int:
    """services.stack.router's own cli, with the ACL (no-acl) and/or the audit (both) taken out."""
    from services.stack import router as r

    if variant == "no-acl":
        def open_without_acl(endpoint: str | list[str], config: str | Path = ROUTER_CONFIG, *,
                             pki: str | Path = ".swab/pki", insecure: bool = False, prefix: str = "",
                             profile: str = "") -> zenoh.Session:
            listen = [endpoint] if isinstance(endpoint, str) else list(endpoint)
            logging.getLogger("swab.router").warning("bench variant: NO access control (whatever the next line says)")
            return zenoh.open(zenoh_config(config, listen=listen, role="router", pki=pki, insecure=insecure))

        r.open_router = open_without_acl
    # Without an ACL the audit has nothing to read (Zenoh's ACL trace log is its whole cost).
    r.RouterAudit = _NoAudit  # type: ignore[assignment,misc]
    return r.cli(argv)


# --- the `motors` peer ------------------------------------------------------------------------------------
def run_peer(ep: str, pki: str, insecure: bool) -> int:
    """`motors`: answers pings at once, runs publishing jobs on its own thread, until SIGTERM."""
    stop = threading.Event()
    stop_on_signals(stop)
    t0 = time.perf_counter()
    s = open_session(BusConfig(prefix=PREFIX, connect=[ep], pki=pki, insecure=insecure), "motors")
    open_s = time.perf_counter() - t0
    jobs: queue.Queue[zenoh.Query] = queue.Queue()

    def on_query(q: zenoh.Query) -> None:
        if q.payload is not None and q.payload.to_bytes() == b"ping":
            q.reply(q.key_expr, PONG)
            q.drop()
        else:
            jobs.put(q)  # a publishing job: done on the main thread, answered when it ends

    ents: list[Any] = [s.declare_queryable(CMD, on_query)]
    pub = s.declare_publisher(STATE, **publisher_options(STATE, PREFIX))
    ents += [pub, s.liveliness().declare_token(KEYS.alive("motors"))]
    print("READY " + json.dumps({"open_s": open_s}), flush=True)
    try:
        while not stop.is_set():
            try:
                q = jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                job = json.loads(q.payload.to_bytes() if q.payload is not None else b"{}")
                sent, took = publish(pub, float(job["rate_hz"]), float(job["seconds"]), stop)
                q.reply(q.key_expr, json.dumps({"sent": sent, "seconds": took}).encode())
            finally:
                q.drop()
    finally:
        for e in reversed(ents):
            e.undeclare()
        s.close()
    return 0


def publish(pub: zenoh.Publisher, rate_hz: float, seconds: float, stop: threading.Event) -> tuple[int, float]:
    """Put 1 KB samples stamped (seq, monotonic ns) at `rate_hz` (RateTimer, as the motors do) or flat out (0)."""
    pad = bytes(PAYLOAD_B - HEADER.size)
    n = 0
    t0 = time.monotonic()
    end = t0 + seconds
    if rate_hz > 0:
        timer = RateTimer(rate_hz, stop)
        while timer.wait() and time.monotonic() < end:
            pub.put(HEADER.pack(n, time.monotonic_ns()) + pad)
            n += 1
    else:
        while time.monotonic() < end and not stop.is_set():
            for _ in range(50):
                pub.put(HEADER.pack(n, time.monotonic_ns()) + pad)
                n += 1
    return n, time.monotonic() - t0


def main() -> int:
    # The test harness's switch to plain TCP must not turn the TLS configurations into TCP ones.
    os.environ.pop(tls.INSECURE_ENV, None)
    if sys.argv[1:2] == ["--router"]:  # the rest is the router's own command line
        return run_router(sys.argv[2], sys.argv[3:])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--peer", metavar="ENDPOINT", required=True)
    ap.add_argument("--pki", required=True)
    ap.add_argument("--insecure", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    logging.getLogger("services.common.bus").setLevel(logging.ERROR)  # the insecure warning
    return run_peer(args.peer, args.pki, args.insecure)


if __name__ == "__main__":
    sys.exit(main())
