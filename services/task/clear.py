"""`swab rearm`'s first half: the operator's clear of every actuator's latch on `<prefix>/safety/clear`."""

from __future__ import annotations

import time
import uuid

import zenoh

from services.common.keys import Keys
from services.common.messages import CodecError, ErrorReply, decode, encode
from services.interfaces.safety import ClearLatch, ClearLatchReply

DEVICES = ("motors", "platform", "vision")


def clear_latches(session: zenoh.Session, keys: Keys, reason: str, timeout_s: float) -> tuple[bool, list[str]]:
    """Query safety/clear once and collect every actuator's answer (the query ends when all have answered,
    or at the timeout). Returns (every answer ok and none refused, one line per device for the operator).

    A device that does not answer is reported, not fatal: it may not run in this profile, and the runner's
    preflight refuses a run while any device it needs is still latched."""
    req = ClearLatch(id=f"cli-{uuid.uuid4().hex[:12]}", stamp_ns=time.time_ns(), seq=0, client="operator",
                     reason=reason[:256])
    ok, lines, seen = True, [], set()
    replies = session.get(keys.safety_clear, payload=encode(req), timeout=timeout_s,
                          target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
    for rep in replies:
        try:
            if rep.ok is not None:
                r = decode(rep.ok.payload.to_bytes(), ClearLatchReply)
            else:
                assert rep.err is not None
                e = decode(rep.err.payload.to_bytes(), ErrorReply)
                ok = False
                lines.append(f"  refused: {e.error.code}: {e.error.message}")
                continue
        except CodecError as exc:
            ok = False
            lines.append(f"  an undecodable answer: {exc}")
            continue
        seen.add(r.device)
        ok = ok and r.ok
        what = "cleared" if r.cleared else ("not latched" if r.ok else "STILL LATCHED")
        moving = ", MOVING" if r.moving else ""
        lines.append(f"  {r.device}: {what} - {r.status}{moving}; {r.message}"
                     + (f" (was: {r.latched_reason})" if r.latched_reason else ""))
    lines += [f"  {d}: no answer within {timeout_s:g} s (not running?)" for d in DEVICES if d not in seen]
    return ok, lines
