"""`python -m services.vision`: parse the command line and run the tool-head service."""

import sys

from services.common.config import run_service_cli
from services.vision.config import load_config
from services.vision.service import main

if __name__ == "__main__":
    sys.exit(run_service_cli("vision", "configs/vision.toml", load_config, main))
