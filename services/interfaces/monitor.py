"""What the monitor answers on `<prefix>/monitor/stats`: what it has logged so far."""

from __future__ import annotations

from typing import Annotated

import msgspec

from services.common.messages import Message

Count = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]


class MonitorStats(Message, kw_only=True):
    """Samples logged per key suffix, rows per entity path, and everything dropped or not decodable."""

    samples: dict[str, Count]
    rows: dict[str, Count]
    invalid: dict[str, Count]
    dropped_inbox: Count = 0
    dropped_camera: Count = 0
    skipped_camera: Count = 0
    decimated: Count = 0
    discarded: Count = 0
    save: str = ""
    uri: str | None = None
