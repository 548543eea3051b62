"""`python -m services.bustools topics|echo|hz|call ...`."""

import sys

from .cli import main

sys.exit(main())
