"""`python -m services.sim`: parse the command line and run the world simulator."""

import sys

from services.common.config import run_service_cli
from services.sim.config import load_config
from services.sim.service import main

if __name__ == "__main__":
    sys.exit(run_service_cli("sim", "configs/sim.toml", load_config, main))
