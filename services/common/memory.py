"""Give the C heap's free pages back to the system (glibc malloc_trim) after a burst of big temporaries."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

_trim = None
try:
    _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    _trim = _libc.malloc_trim
    _trim.argtypes = [ctypes.c_size_t]
    _trim.restype = ctypes.c_int
except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to trim, the heap stays as it is
    log.debug("malloc_trim not available")


def trim() -> bool:
    """Return free heap pages (every arena) to the system; False where the C library has no malloc_trim.

    numpy's temporaries of a few MB come from the heap once glibc's mmap threshold has risen past them, and
    freed they stay resident: a service that computes in bursts (IK, plans) grows by its largest burst.
    Costs 0.1-0.3 ms: call it when idle, never on a control path.
    """
    if _trim is None:
        return False
    _trim(0)
    return True
