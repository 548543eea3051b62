"""`swab rearm`'s clear: every actuator's latch on `<prefix>/safety/clear` (or only their answers: a dry run)."""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass, field

import zenoh

from services.common.encoding import json_encoding
from services.common.keys import Keys
from services.common.messages import CodecError, ErrorReply, decode, encode
from services.interfaces.safety import ClearLatch, ClearLatchReply

DEVICES = ("motors", "platform", "vision")


@dataclass
class Answers:
    """Every device's answer to one clear: the replies by device, and the problems (one line each)."""

    replies: dict[str, ClearLatchReply] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)


def query_clear(session: zenoh.Session, keys: Keys, reason: str, timeout_s: float, dry_run: bool = False,
                client: str = "operator") -> Answers:
    """Query safety/clear once and collect every actuator's answer (the query ends when all have answered,
    or at the timeout)."""
    req = ClearLatch(id=f"cli-{uuid.uuid4().hex[:12]}", stamp_ns=time.time_ns(), seq=0, client=client,
                     reason=reason[:256], dry_run=dry_run)
    out = Answers()
    replies = session.get(keys.safety_clear, payload=encode(req), encoding=json_encoding(ClearLatch),
                          timeout=timeout_s, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)
    for rep in replies:
        try:
            if rep.ok is not None:
                r = decode(rep.ok.payload.to_bytes(), ClearLatchReply)
                out.replies[r.device] = r
            else:
                assert rep.err is not None
                e = decode(rep.err.payload.to_bytes(), ErrorReply)
                out.problems.append(f"  refused: {e.error.code}: {e.error.message}")
        except CodecError as exc:
            out.problems.append(f"  an undecodable answer: {exc}")
    return out


def line(r: ClearLatchReply) -> str:
    """One device's answer for the operator."""
    what = "cleared" if r.cleared else ("not latched" if r.ok else "STILL LATCHED")
    moving = ", MOVING" if r.moving else ""
    return (f"  {r.device}: {what} - {r.status}{moving}; {r.message}"
            + (f" (was: {r.latched_reason})" if r.latched_reason else ""))


def clear_latches(session: zenoh.Session, keys: Keys, reason: str, timeout_s: float) -> tuple[bool, list[str]]:
    """Clear every actuator's latch. Returns (every answer ok and none refused, one line per device).

    A device that does not answer is reported, not fatal: it may not run in this profile, and the runner's
    preflight refuses a run while any device it needs is still latched."""
    a = query_clear(session, keys, reason, timeout_s)
    lines = [line(a.replies[d]) for d in DEVICES if d in a.replies] + a.problems
    lines += [f"  {d}: no answer within {timeout_s:g} s (not running?)" for d in DEVICES if d not in a.replies]
    return not a.problems and all(r.ok for r in a.replies.values()), lines
