"""The task runner service: the procedure's state machine on the bus, with the sample ledger."""

from __future__ import annotations

import datetime
import logging
import threading
import time

from services.common.bus import Node
from services.common.clock import SimClock
from services.common.config import resolve
from services.common.pseudonym import key_path, load_or_create
from services.common.runtime import stop_on_signals

from .config import TaskConfig, load_procedure
from .inputs import PERIODIC
from .ledger import Ledger
from .machine import STEPPING
from .restinbox import RestInbox
from .runner import Runner
from .steps import make_step

log = logging.getLogger(__name__)

SERVICE = "task"


def main(cfg: TaskConfig, config_path: str = "configs/task.toml") -> None:
    params = load_procedure(str(resolve(config_path, cfg.task.procedure)))
    pseudonym = load_or_create(key_path(cfg.task.pseudonym_key))  # before the ledger: no key, no runs
    ledger = Ledger(cfg.task.ledger)
    if n := ledger.fill_refs(pseudonym.ref):
        log.info("gave %d ledger rows from before pseudonyms their patient ref", n)
    # Rows a crashed runner left `running` are not running: say so before taking new runs.
    now = time.time_ns()
    found = datetime.datetime.fromtimestamp(now / 1e9, datetime.UTC).isoformat(timespec="seconds")
    for run_id in ledger.interrupt_running(now, f"found interrupted at start-up, {found}"):
        log.warning("run %s was interrupted by a crash of the task runner: marked interrupted", run_id)
    stop = threading.Event()
    stop_on_signals(stop)
    # The runner's clock is the newest stamp it has received: decisions replay exactly.
    node = Node(SERVICE, cfg.bus, SimClock())
    node.inbox = inbox = RestInbox(node.inbox.maxsize)  # before anything is declared: nothing is in the old one
    try:
        runner = Runner(node, ledger, params, make_step, cfg=cfg.task, recording_path=cfg.task.recording,
                        connected=lambda: bool(list(node.session.info.routers_zid())), pseudonym=pseudonym)
        # While a step runs every input wakes the dispatcher (supervision, waits); between runs a periodic
        # state waits for the next turn or the next waking item (RestInbox).
        inbox.lazy = lambda tag: tag in PERIODIC and runner.state not in STEPPING
        runner.declare()
        node.announce()
        log.info("task runner up (procedure %s, ledger %s)", params.name, cfg.task.ledger)
        runner.run(stop)
    finally:
        node.close()
        ledger.close()
        log.info("task runner stopped")
