"""`swab up`: run the stack in the foreground with a live status line until Ctrl-C or SIGTERM."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

from services.common import pki, tls
from services.common.bus import BusConfig
from services.common.config import ConfigError, setup_logging
from services.common.pki import PkiError
from services.common.runtime import stop_on_signals

from .config import load_stack
from .launcher import Stack, StackError

log = logging.getLogger("swab.up")


def status_line(stack: Stack) -> str:
    marks = " ".join(f"{n}:{stack.status(n)}" for n in stack.names)
    t = stack.task_state
    task = "" if t is None else (f" | task {t.state.value} {t.step}/{t.n_steps}"
                                 f"{' paused' if t.paused else ''}{' - ' + t.last_error if t.last_error else ''}")
    return f"[{time.strftime('%H:%M:%S')}] {marks}{task}"


def prepare_security(bus: BusConfig) -> None:
    """Secure by default: make the local PKI on first use (a hospital's certificates are used as they are)."""
    if tls.insecure_requested(bus.insecure):
        log.warning("%s", tls.INSECURE_WARNING)
        return
    d = tls.pki_path(bus.pki)
    if pki.ensure(d):
        log.info("made a local certificate authority and one certificate per role in %s (`swab certs show`)", d)


def cli(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swab up", description="Start the router and every service.")
    ap.add_argument("--backend", choices=["sim", "real"], default="sim", help="simulated or real hardware")
    ap.add_argument("--config", default="configs", metavar="DIR", help="configuration set (default configs)")
    ap.add_argument("--endpoint", default=None, help="router endpoint (default from stack.toml)")
    ap.add_argument("--router", choices=["embedded", "external"], default=None,
                    help="run the router here (embedded) or join one on --endpoint (external); default stack.toml")
    ap.add_argument("--pki", default=None, metavar="DIR",
                    help="the deployment's certificates (default [bus].pki, .swab/pki; made on first use)")
    ap.add_argument("--insecure", action="store_true",
                    help="plain TCP, no authentication, no access control (development only; logged loudly)")
    ap.add_argument("--log-dir", default=None, help="service logs (default runs/up-<time>)")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log verbosity")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    try:
        cfg = load_stack(args.config)
    except ConfigError as exc:
        sys.stderr.write(f"swab up: {exc}\n")
        return 2
    if args.pki:
        cfg.bus.pki = args.pki
    if args.insecure:
        cfg.bus.insecure = True
    try:
        prepare_security(cfg.bus)
    except (PkiError, OSError) as exc:
        sys.stderr.write(f"swab up: {exc}\n")
        return 2
    log_dir = Path(args.log_dir or f"runs/up-{time.strftime('%Y%m%d-%H%M%S')}")
    stop = threading.Event()
    stop_on_signals(stop)
    stack = Stack(cfg, args.config, args.backend, log_dir, args.endpoint, router=args.router)
    failures: list[str] = []

    def give_up(message: str) -> None:
        failures.append(message)
        stop.set()

    rc = 0
    try:
        stack.start()
        log.info("stack up on %s (%s router): %s (logs in %s); Ctrl-C stops it", stack.endpoint,
                 stack.router_mode, ", ".join(stack.names), log_dir)
        # A dead service is restarted: every actuator starts disabled and the task runner faults on the lost
        # token until a re-arm, so a restart never moves anything (docs/timing.md, services/stack/supervise.py).
        stack.supervise(give_up)
        last = ""
        while not stop.wait(1.0):
            line = status_line(stack)
            if line.split("] ", 1)[1] != last:
                log.info("%s", line)
                last = line.split("] ", 1)[1]
        if failures:
            log.error("%s", failures[0])
            rc = 1
    except StackError as exc:
        log.error("%s", exc)
        rc = 1
    finally:
        codes = stack.stop()
        bad = {n: c for n, c in codes.items() if c not in (0, None)}
        if bad and rc == 0:
            log.warning("services exited with non-zero codes: %s", bad)
        log.info("stack stopped")
    return rc
