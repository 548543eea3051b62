"""`python -m services.task`: parse the command line and run the task runner."""

import sys

from services.common.config import run_service_cli
from services.task.config import load_config
from services.task.service import main

if __name__ == "__main__":
    sys.exit(run_service_cli("task", "configs/task.toml", load_config, main))
