"""`python -m services.platform`: parse the command line and run the base-stage service."""

import sys

from services.common.config import run_service_cli
from services.platform.config import load_config
from services.platform.service import main

if __name__ == "__main__":
    sys.exit(run_service_cli("platform", "configs/platform.toml", load_config, main))
