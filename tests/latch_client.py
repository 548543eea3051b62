"""The operator's clear for tests: one `safety/clear` query answered by every actuator, and the bad payloads."""

from __future__ import annotations

import time

import zenoh

from services.common.keys import Keys
from services.common.latch import RELEASE_S
from services.common.messages import ErrorReply, decode, encode
from services.interfaces.safety import MAX_CLEAR_BYTES, ClearLatch, ClearLatchReply


def clear(session: zenoh.Session, keys: Keys, rid: str, client: str = "operator", reason: str = "test",
          timeout_s: float = 5.0) -> tuple[dict[str, ClearLatchReply], list[ErrorReply]]:
    """Every device's reply to one clear (by `device`) and the error replies; the query ends when every
    queryable has answered (or at the timeout)."""
    req = ClearLatch(id=rid, stamp_ns=time.time_ns(), seq=0, client=client, reason=reason)
    return raw_clear(session, keys, encode(req), timeout_s)


def wait_released(last_estop_rx_ns: int, margin_s: float = 0.05) -> None:
    """Until the devices take the e-stop for released: RELEASE_S after its last sample arrived (the devices'
    wall clock, this machine's). A hold-off the contract defines, not a synchronisation: a clear sooner is
    refused "e-stop still asserted" (tests/test_recovery.py proves that)."""
    time.sleep(max(0.0, last_estop_rx_ns / 1e9 + RELEASE_S + margin_s - time.time()))


def raw_clear(session: zenoh.Session, keys: Keys, payload: bytes,
              timeout_s: float = 5.0) -> tuple[dict[str, ClearLatchReply], list[ErrorReply]]:
    ok: dict[str, ClearLatchReply] = {}
    errors: list[ErrorReply] = []
    for rep in session.get(keys.safety_clear, payload=payload, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                           consolidation=zenoh.ConsolidationMode.NONE):
        if rep.ok is not None:
            r = decode(rep.ok.payload.to_bytes(), ClearLatchReply)
            assert r.device not in ok, f"two replies from {r.device}"
            ok[r.device] = r
        else:
            assert rep.err is not None
            errors.append(decode(rep.err.payload.to_bytes(), ErrorReply))
    return ok, errors


def one_clear(session: zenoh.Session, keys: Keys, rid: str, device: str, **kw: object) -> ClearLatchReply:
    """The one device under test answers the clear, with its id echoed."""
    t0 = time.monotonic()
    ok, errors = clear(session, keys, rid, **kw)  # type: ignore[arg-type]
    print(f"clear {rid} -> {device}: answered in {(time.monotonic() - t0) * 1e3:.1f} ms")
    assert not errors and list(ok) == [device], (ok, errors)
    assert ok[device].id == rid
    return ok[device]


HEAD = '"stamp_ns":1,"seq":0'
# Bad ClearLatch payloads and what the error must name (the code, then a piece of the message).
BAD_CLEARS: list[tuple[bytes, str, str]] = [
    (b"not json at all", "malformed", "ClearLatch"),
    (('{"id":"b1",' + HEAD + ',"client":"operator","reason":"x","force":true}').encode(), "invalid_message",
     "force"),
    (('{"id":"b2",' + HEAD + ',"reason":"no client"}').encode(), "invalid_message", "client"),
    ((b'{"id":"b3","stamp_ns":-1,"seq":0,"client":"operator"}'), "invalid_message", "stamp_ns"),
    (('{"id":"b4",' + HEAD + ',"client":"operator","reason":"' + "x" * 300 + '"}').encode(), "invalid_message",
     "reason"),
    (('{"id":"b5",' + HEAD + ',"client":"bad name!"}').encode(), "invalid_message", "client"),
    (('{"id":"b6",' + HEAD + ',"client":"operator","reason":"' + "y" * MAX_CLEAR_BYTES + '"}').encode(),
     "too_large", "bytes"),
]


def assert_bad_clears_refused(session: zenoh.Session, keys: Keys, devices: int = 1) -> None:
    """Each bad payload gets an error reply from every device, naming the problem; none is answered ok."""
    for payload, code, word in BAD_CLEARS:
        ok, errors = raw_clear(session, keys, payload)
        assert not ok, (payload[:80], ok)
        assert len(errors) == devices, (payload[:80], errors)
        for e in errors:
            assert e.error.code == code and word in e.error.message, (payload[:80], e)
            assert "nothing was cleared" in e.error.message, e


def old_clear_fault(rid: str, client: str = "task") -> bytes:
    """An old client's `clear_fault` on a device's command API (the body every one of them used to take)."""
    return f'{{"cmd":"clear_fault","id":"{rid}",{HEAD},"client":"{client}"}}'.encode()
