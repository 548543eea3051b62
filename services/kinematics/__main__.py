"""`python -m services.kinematics`: parse the command line and run the service."""

import sys

from services.common.config import run_service_cli
from services.kinematics.config import load_config
from services.kinematics.service import main

if __name__ == "__main__":
    sys.exit(run_service_cli("kinematics", "configs/kinematics.toml", load_config, main))
