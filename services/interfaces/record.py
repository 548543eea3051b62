"""The recorder's status reply: `<prefix>/record/status?received=N;timeout=S`."""

from __future__ import annotations

from typing import Annotated

import msgspec

Count = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]


class RecordStatus(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Answered once `received` messages are written (or the query's `timeout` passes)."""

    path: Annotated[str, msgspec.Meta(max_length=4096)]
    received: Count
    written: Count
    dropped: Count
    chunks: Count
