"""Plot rows held per entity and sent as one chunk per flush (rr.send_columns): one native call, not one a sample."""

from __future__ import annotations

import logging
import time

import numpy as np
import pyarrow as pa
import rerun as rr

log = logging.getLogger(__name__)

SCALAR = -1  # the width of a row that is one float (not a list of series)
_SCALARS = rr.Scalars.descriptor_scalars()


class PlotBuffer:
    """Scalar rows of the plot entities, sent per entity as one column chunk at each flush.

    Each rerun log call costs ~0.2 ms of native work whatever its size; the plots take a row per sample of
    six streams. A row keeps what `rr.log` would have stamped it with: its `source` stamp (the message's)
    and its `log_time` (the wall clock when it was taken; send_columns adds no timeline of its own), so a
    viewer sees the same values at the same times, at most one flush period later.
    """

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        # entity path -> (row width, source stamps, log times, values)
        self._rows: dict[str, tuple[int, list[int], list[int], list[float | list[float]]]] = {}
        self.pending = 0  # rows held
        self.chunks = 0  # column chunks sent

    def add(self, path: str, source_ns: int, value: float | list[float]) -> None:
        """Hold one row (a float, or a non-empty list of series) stamped `source_ns` and now."""
        width = len(value) if isinstance(value, list) else SCALAR
        rows = self._rows.get(path)
        if rows is not None and rows[0] != width:  # one chunk holds rows of one shape: send the others first
            self._send(path)
            rows = None
        if rows is None:
            rows = self._rows[path] = (width, [], [], [])
        rows[1].append(source_ns)
        rows[2].append(time.time_ns())
        rows[3].append(value)
        self.pending += 1

    def flush(self) -> None:
        """Send every held row (one send_columns per entity)."""
        for path in list(self._rows):
            self._send(path)

    def _send(self, path: str) -> None:
        width, source, wall, values = self._rows.pop(path)
        self.pending -= len(source)
        self.chunks += 1
        n, w = len(values), 1 if width == SCALAR else width
        flat = np.asarray(values, dtype=np.float64).reshape(-1)
        # The arrays rr.TimeColumn and rr.Scalars.columns would make, built directly: their generic input
        # handling cost ~0.5 ms a call, more than the native send itself (~0.18 ms).
        column = rr.ComponentColumn(_SCALARS, _Batch(pa.array(flat)),
                                    offsets=np.arange(0, n * w + 1, w, dtype=np.int32))
        self.rec.send_columns(path, indexes=[_Times("source", source), _Times("log_time", wall)], columns=[column])


class _Batch:
    """A ready arrow array as a rerun.ComponentBatchLike."""

    def __init__(self, arr: pa.Array) -> None:
        self.arr = arr

    def as_arrow_array(self) -> pa.Array:
        return self.arr


class _Times:
    """Nanosecond timestamps as a rerun.TimeColumnLike (a timestamp timeline, like rr.set_time's)."""

    def __init__(self, name: str, ns: list[int]) -> None:
        self.name = name
        self.arr = pa.array(np.asarray(ns, dtype="datetime64[ns]"), pa.timestamp("ns"))

    def timeline_name(self) -> str:
        return self.name

    def as_arrow_array(self) -> pa.Array:
        return self.arr
