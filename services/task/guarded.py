"""Guarded stage motion: a path that stops, acknowledged, as soon as an input meets a condition (first contact)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from services.interfaces.platform import (
    MAX_SEGMENTS,
    MIN_SEGMENT_MM,
    BaseCmd,
    BaseReply,
    BaseRequest,
    BaseSegment,
    DoneReason,
)

from . import moves as mv
from .context import RunContext
from .ops import Query, Step, StepFailed, Until, Wait
from .world import Scan


def guarded_path(r: RunContext, segments: list[tuple[np.ndarray, float]], hist: str, pred: Callable[[Any], bool],
                 what: str, feeds: frozenset[str] = frozenset()) -> Step:
    """Move the stage through `segments` (as `moves.stage_path`) while watching the inputs of `hist`: the first
    one stamped after the mark that satisfies `pred` stops the stage (an acknowledged stop, the stage at rest)
    and is returned; None when the path arrived without it.

    A guarded move instead of stop-and-go steps: the stage never waits at rest for a reading, and the reading
    that trips the guard is acted on within one sensor period, one stage cycle and the stage's quick stop
    (at 8 mm/s about 0.5 mm, half a former 1 mm contact step), so first contact is met more gently than by
    steps. Where the stage cannot blend paths, each segment is its own guarded move. `feeds`: the on-demand
    inputs subscribed while it runs (the force loop's track, from its insertion on).
    """
    segs = [(np.asarray(d, dtype=float), float(v)) for d, v in segments
            if float(np.linalg.norm(d)) >= MIN_SEGMENT_MM]
    if len(segs) > MAX_SEGMENTS:
        raise StepFailed("bad_request", f"a guarded path of {len(segs)} segments (at most {MAX_SEGMENTS})")
    scan = Scan(r.mark + 1, r.mark + int(3600e9), lambda m: m.stamp_ns, pred)
    batches = [segs] if len(segs) > 1 and r.stage_paths else [[s] for s in segs]
    for k, batch in enumerate(batches):
        try:
            hit = yield from _guarded(r, batch, hist, scan, what, feeds)
        except StepFailed as f:
            if f.code != "unsupported" or len(batch) == 1:
                raise
            r.stage_paths = False
            r.note(f"the stage cannot blend paths ({f.message}): consecutive guarded moves instead")
            rest: list[list[tuple[np.ndarray, float]]] = [[s] for s in batch]
            return (yield from _each(r, rest + batches[k + 1:], hist, scan, what, feeds))
        if hit is not None:
            return hit
    return None


def _each(r: RunContext, batches: list[list[tuple[np.ndarray, float]]], hist: str, scan: Scan, what: str,
          feeds: frozenset[str]) -> Step:
    for batch in batches:
        hit = yield from _guarded(r, batch, hist, scan, what, feeds)
        if hit is not None:
            return hit
    return None


def _guarded(r: RunContext, segs: list[tuple[np.ndarray, float]], hist: str, scan: Scan, what: str,
             feeds: frozenset[str]) -> Step:
    hdr = mv.header(r)
    if len(segs) == 1:
        (d, v), = segs
        req = BaseRequest(**hdr, cmd=BaseCmd.MOVE, client=mv.CLIENT, wait=True, delta_mm=[float(x) for x in d],
                          speed_mm_s=v)
    else:
        req = BaseRequest(**hdr, cmd=BaseCmd.PATH, client=mv.CLIENT, wait=True, segments=[
            BaseSegment(delta_mm=[float(x) for x in d], speed_mm_s=v) for d, v in segs])
    timeout_s = r.params.timeouts.base_s
    move = Query(r.keys.base_cmd, req, BaseReply, timeout_s, motion=True)
    # The guard outlives the move's own timeout, so a move that never answers fails as the move's timeout.
    guard = Until(lambda w: scan(getattr(w, hist)), timeout_s + 1.0, what, feeds=feeds)
    op, value, exc = yield Wait([move, guard])
    if op is move:
        if exc is not None:
            raise exc
        mv.apply_base_reply(r, value, req.cmd.value, motion=True)
        return None
    if exc is not None:
        raise exc
    hit = value
    mv.mark(r, hit.stamp_ns)
    # Contact: stop, and wait for both the stop's reply and the move's own (`stopped`), each at rest.
    stop_req = BaseRequest(**mv.header(r), cmd=BaseCmd.STOP, client=mv.CLIENT)
    stop = Query(r.keys.base_cmd, stop_req, BaseReply, r.params.timeouts.query_s)
    pending: list[Query] = [stop, move]
    keep = [Until(lambda _w: None, 3600.0, "the feeds kept", feeds=feeds)] if feeds else []
    while pending:
        op, value, exc = yield Wait([*pending, *keep])
        pending = [q for q in pending if q is not op]
        if exc is not None:
            raise exc
        if op is stop:
            mv.apply_base_reply(r, value, "stop", motion=False)
        elif value.result != "stopped" or value.reason not in (None, DoneReason.STOPPED):
            # Ended otherwise (e-stop, fault, deadman) or arrived before the stop: the device's answer rules.
            mv.apply_base_reply(r, value, req.cmd.value, motion=value.result != "arrived")
        else:
            mv.apply_base_reply(r, value, req.cmd.value, motion=False)
    return hit
