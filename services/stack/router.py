"""`python -m services.stack.router --listen tcp/127.0.0.1:PORT`: a Zenoh router as its own process."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

from services.common import realtime
from services.common.config import setup_logging
from services.common.launch import ROOT, RouterProcess, open_router
from services.common.runtime import stop_on_signals

log = logging.getLogger("swab.router")


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.stack.router", description=__doc__)
    ap.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                    help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--config", default=str(ROOT / "configs/zenoh/router.json5"),
                    help="router session config (JSON5; default configs/zenoh/router.json5)")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    realtime.apply("router")
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        router = open_router(args.listen, args.config)
    except Exception as exc:  # zenoh raises its own ZError (port in use, bad endpoint); BusError for the config
        log.error("cannot start the router on %s: %s", ", ".join(args.listen), exc)
        return 1
    try:
        # RouterProcess waits for this line: the router accepts sessions from now on.
        log.info("%s %s", RouterProcess.READY, ", ".join(args.listen))
        while not stop.wait(1.0):
            pass
    finally:
        router.close()
        log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
