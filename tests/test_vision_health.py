"""The tool head's health bookkeeping: a report racing the status never makes an age the message refuses."""

from __future__ import annotations

import time

from services.common.messages import encode
from services.vision.health import Health


def test_a_reading_newer_than_the_status_clock_is_age_zero_not_negative():
    """The sensor and camera loops report from their own threads: one that reports after the status read
    the clock gave a negative age, ToolStatus refused it, and the tool head exited (seen under load)."""
    h = Health("tip", "SimCamera", "SimToolSensor", 1.0, 0.5)
    h.camera_ok(30.0)
    h.sensor_ok()
    later = time.monotonic() + 1.0  # as if stamped by another thread after the status' own clock read
    h._frame_at = h._reading_at = later
    st = h.status(1, 0)
    assert st.frame_age_s == 0.0 and st.reading_age_s == 0.0
    encode(st)  # accepted by its own type
