"""`swab up` / `python -m services.stack`: parse the command line and run the stack."""

import sys

from services.stack.up import cli

if __name__ == "__main__":
    sys.exit(cli())
