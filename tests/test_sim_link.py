"""The simulator's stage link over Zenoh: its queries reach the link thread through Zenoh's own channel."""

from __future__ import annotations

import time

import msgspec

from services.common.bus import RequestError, request
from services.common.messages import ErrorReply, decode
from services.interfaces.sim_stage import SimStageCmd, SimStageReply, SimStageRequest


def _status(session, keys, rid: str) -> SimStageReply:
    return request(session, keys.sim_stage_cmd, SimStageRequest(id=rid, stamp_ns=time.time_ns(), seq=0,
                                                                cmd=SimStageCmd.STATUS), SimStageReply, 5.0)


def test_link_answers_refuses_ignores_wildcards_and_stops(session, keys, start_service):
    sp = start_service("sim")
    assert _status(session, keys, "a").id == "a"
    # A malformed request is an error reply naming the problem, and the link goes on.
    reps = list(session.get(keys.sim_stage_cmd, payload=b"{not json", timeout=5.0))
    assert len(reps) == 1 and reps[0].err is not None
    assert decode(reps[0].err.payload.to_bytes(), ErrorReply).error.code == "malformed"
    # A wildcard query carries no request: dropped unanswered, its final reply out at once (not the timeout).
    req = msgspec.json.encode(SimStageRequest(id="w", stamp_ns=1, seq=0, cmd=SimStageCmd.STATUS))
    t0 = time.monotonic()
    assert list(session.get(keys.sim_stage_cmd.rsplit("/", 1)[0] + "/*", payload=req, timeout=10.0)) == []
    assert time.monotonic() - t0 < 8.0
    assert _status(session, keys, "b").id == "b"
    # SIGTERM: the link's queryable undeclared, its thread ended, the process out cleanly.
    assert sp.stop() == 0
    assert "world simulator stopped" in sp.output()
    try:
        _status(session, keys, "c")
    except RequestError as exc:
        assert exc.code == "timeout"
    else:
        raise AssertionError("a stopped simulator answered")
