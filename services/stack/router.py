"""`python -m services.stack.router --listen tls/127.0.0.1:PORT`: a Zenoh router (mTLS, ACL) as its own process."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

from services.common import realtime, tls
from services.common.config import setup_logging
from services.common.launch import ROOT, RouterProcess, open_router
from services.common.runtime import stop_on_signals
from services.common.zenoh_log import RouterAudit

log = logging.getLogger("swab.router")


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.stack.router", description=__doc__)
    ap.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                    help="endpoint to listen on, e.g. tls/127.0.0.1:7447 (repeatable)")
    ap.add_argument("--config", default=str(ROOT / "configs/zenoh/router.json5"),
                    help="router session config (JSON5; default configs/zenoh/router.json5)")
    ap.add_argument("--pki", default=".swab/pki", metavar="DIR",
                    help="the deployment's certificates (ca.pem, router.pem/.key; default .swab/pki)")
    ap.add_argument("--insecure", action="store_true",
                    help="plain TCP, no authentication, no access control (development only)")
    ap.add_argument("--prefix", default="swab", help="key prefix the access control is generated for")
    ap.add_argument("--profile", default="sim", choices=["sim", "real"],
                    help="`real` denies every sim/** key (default sim)")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    realtime.apply("router")
    stop = threading.Event()
    stop_on_signals(stop)
    secure = not tls.insecure_requested(args.insecure)
    audit = RouterAudit().start() if secure else None
    try:
        router = open_router(args.listen, args.config, pki=args.pki, insecure=args.insecure, prefix=args.prefix,
                             profile=args.profile)
    except Exception as exc:  # zenoh raises its own ZError (port in use, bad endpoint); BusError for the config
        log.error("cannot start the router on %s: %s", ", ".join(args.listen), exc)
        if audit is not None:
            audit.stop()
        return 1
    try:
        if secure:
            log.info("mutual TLS with %s; access control: deny by default, %s profile, prefix %s", args.pki,
                     args.profile, args.prefix)
        # RouterProcess waits for this line: the router accepts sessions from now on.
        log.info("%s %s", RouterProcess.READY, ", ".join(args.listen))
        while not stop.wait(1.0):
            pass
    finally:
        router.close()
        if audit is not None:
            audit.stop()
        log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(cli())
