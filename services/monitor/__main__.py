"""`python -m services.monitor`: parse the command line and run the monitor."""

import sys

from services.monitor.cli import cli

if __name__ == "__main__":
    sys.exit(cli())
