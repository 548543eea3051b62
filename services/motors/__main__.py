"""`python -m services.motors`: parse the command line and run the service."""

import sys

from services.common.config import run_service_cli
from services.motors.config import load_config
from services.motors.service import main

if __name__ == "__main__":
    sys.exit(run_service_cli("motors", "configs/motors.toml", load_config, main))
