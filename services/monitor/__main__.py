"""`python -m services.monitor`: parse the command line and run the monitor."""

import os
import sys

# Before rerun (and with it pyarrow) is imported: both allocators read these once, at load. Arrow's own
# jemalloc pool and mimalloc (rerun's Rust side) otherwise keep freed pages for reuse; every logged row
# passes through both, and a run left ~11 MB more resident that way (measured, bench/stack-style run).
# setdefault: an operator's own setting wins.
os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")
os.environ.setdefault("MIMALLOC_PURGE_DELAY", "0")

from services.monitor.cli import cli  # after the allocator settings above

if __name__ == "__main__":
    sys.exit(cli())
