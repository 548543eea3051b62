"""The task runner service: the procedure's state machine on the bus, with the sample ledger."""

from __future__ import annotations

import logging
import threading

from services.common.bus import Node
from services.common.clock import SimClock
from services.common.config import resolve
from services.common.runtime import stop_on_signals

from .config import TaskConfig, load_procedure
from .ledger import Ledger
from .runner import Runner
from .steps import make_step

log = logging.getLogger(__name__)

SERVICE = "task"


def main(cfg: TaskConfig, config_path: str = "configs/task.toml") -> None:
    params = load_procedure(str(resolve(config_path, cfg.task.procedure)))
    ledger = Ledger(cfg.task.ledger)
    stop = threading.Event()
    stop_on_signals(stop)
    # The runner's clock is the newest stamp it has received: decisions replay exactly.
    node = Node(SERVICE, cfg.bus, SimClock())
    try:
        runner = Runner(node, ledger, params, make_step, heartbeat_s=cfg.task.heartbeat_s,
                        recording_path=cfg.task.recording)
        runner.declare()
        node.announce()
        log.info("task runner up (procedure %s, ledger %s)", params.name, cfg.task.ledger)
        runner.run(stop)
    finally:
        node.close()
        ledger.close()
        log.info("task runner stopped")
