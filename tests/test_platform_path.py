"""The base stage's `path` command as processes over Zenoh: blended segments, stops and safety mid-path, refusals."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from services.common.messages import encode
from services.interfaces.platform import (
    BaseCmd,
    BaseEvent,
    BaseEventKind,
    BaseReply,
    BaseSegment,
    BaseState,
    BaseStatus,
    DoneReason,
)
from services.interfaces.safety import EStop

from .test_platform import STOP_20_S, raw_error, stage, still

pytestmark = pytest.mark.integration


def seg(dz: float, speed: float, dx: float = 0.0) -> dict[str, object]:
    return {"delta_mm": [dx, 0.0, dz], "speed_mm_s": speed}


def segments(*items: dict[str, object]) -> list[BaseSegment]:
    return [BaseSegment(**it) for it in items]  # type: ignore[arg-type]


def start_waiting(c, **kw) -> tuple[threading.Thread, list[BaseReply]]:
    out: list[BaseReply] = []
    t = threading.Thread(target=lambda: out.append(c(BaseCmd.PATH, wait=True, timeout=30.0, **kw)))
    t.start()
    return t, out


def test_path_passes_its_junction_without_stopping_and_keeps_each_segments_speed(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        k = w.n(BaseState)
        rep = c(BaseCmd.PATH, segments=segments(seg(40.0, 100.0), seg(10.0, 8.0)), wait=True)
        assert rep.result == "arrived" and rep.reason is DoneReason.COMPLETED and not rep.moving
        assert rep.offset_mm == pytest.approx([0.0, 0.0, 50.0], abs=1e-6) and rep.status is BaseStatus.IDLE
        assert 40.0 / 100.0 + 10.0 / 8.0 < rep.duration_s < 40.0 / 100.0 + 10.0 / 8.0 + 1.0
        ev = w.wait(BaseEvent, lambda e: e.kind is BaseEventKind.DONE and e.cmd_id == rep.id)
        assert ev.reason is DoneReason.COMPLETED and ev.cmd is BaseCmd.PATH
        states = [s for s in w.since(BaseState, k) if s.active_cmd_id == rep.id]
        assert len(states) > 40 and all(s.moving for s in states)
        fast = [s for s in states if s.offset_mm[2] < 40.0 - 1e-6]
        slow = [s for s in states if s.offset_mm[2] > 40.0 + 1e-6]
        assert fast and slow and max(s.velocity_mm_s[2] for s in fast) <= 100.0 + 1e-6
        assert max(s.velocity_mm_s[2] for s in fast) > 50.0
        assert max(s.velocity_mm_s[2] for s in slow) <= 8.0 + 1e-6  # the slow segment's cap, everywhere in it
        # Through the junction at speed: the slowest state between the ramps still moves at about 8 mm/s.
        middle = [s for s in states if 5.0 < s.offset_mm[2] < 49.0]
        assert min(s.velocity_mm_s[2] for s in middle) > 7.0
        assert all(s.velocity_mm_s[:2] == [0.0, 0.0] for s in states)


def test_stop_mid_path_decelerates_and_is_acknowledged_at_rest(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        k = w.n(BaseState)
        mover, waiting = start_waiting(c, segments=segments(seg(100.0, 50.0), seg(20.0, 8.0)))
        fast = w.wait(BaseState, lambda s: s.velocity_mm_s[2] > 45.0, after=k)
        c.reject(BaseCmd.PATH, "busy", segments=segments(seg(1.0, 8.0)))
        stop = c(BaseCmd.STOP)
        assert stop.result == "stopped" and not stop.moving and stop.velocity_mm_s == [0.0, 0.0, 0.0]
        assert stop.status is BaseStatus.IDLE
        mover.join(10.0)
        assert waiting and waiting[0].result == "stopped" and waiting[0].reason is DoneReason.STOPPED
        assert fast.offset_mm[2] < waiting[0].offset_mm[2] < 100.0 and waiting[0].offset_mm == stop.offset_mm
        ramp = [s for s in w.since(BaseState, k) if s.seq >= fast.seq]
        # Decelerated by the drives' quick stop (20 ms from 50 mm/s: a cycle or two), only slowing down once
        # the stop applied, never reversing.
        top = max(range(len(ramp)), key=lambda i: ramp[i].velocity_mm_s[2])
        after = ramp[top:]
        assert after[0].moving and all(s.velocity_mm_s[2] >= 0.0 for s in after)
        assert all(b.velocity_mm_s[2] <= a.velocity_mm_s[2] + 1e-6 for a, b in itertools.pairwise(after))
        still(w, w.n(BaseState))


def test_deadman_mid_path_stops_it(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        k = w.n(BaseState)
        mover, waiting = start_waiting(c, segments=segments(seg(30.0, 20.0), seg(30.0, 10.0)))
        w.wait(BaseState, lambda s: s.velocity_mm_s[2] > 19.99, after=k)
        last = c.silence()
        stopped = w.wait(BaseState, lambda s: not s.moving and s.stamp_ns > last, after=k)
        assert (stopped.stamp_ns - last) / 1e9 <= 0.150 + STOP_20_S + 0.1
        mover.join(10.0)
        assert waiting and waiting[0].reason is DoneReason.DEADMAN and waiting[0].result == "stopped"
        assert stopped.status is BaseStatus.IDLE and 0.0 < stopped.offset_mm[2] < 60.0
        still(w, w.n(BaseState))


def test_estop_mid_path_stops_it_at_once(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        k = w.n(BaseState)
        mover, waiting = start_waiting(c, segments=segments(seg(30.0, 20.0), seg(30.0, 10.0)))
        w.wait(BaseState, lambda s: s.moving, after=k)
        session.put(keys.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=0, source="test", reason="mid-path")))
        hit = w.wait(BaseState, lambda s: s.status is BaseStatus.ESTOP, after=k)
        assert not hit.moving and hit.velocity_mm_s == [0.0, 0.0, 0.0]  # the e-stop: at once
        mover.join(10.0)
        assert waiting and waiting[0].reason is DoneReason.ESTOP
        c.reject(BaseCmd.PATH, "estop", segments=segments(seg(1.0, 8.0)))
        still(w, w.n(BaseState))


def test_bad_paths_are_refused_naming_the_segment_and_nothing_moves(start_service, session, keys):
    with stage(start_service, session, keys) as r:
        c, w = r.c, r.w
        c(BaseCmd.ENABLE)
        k = w.n(BaseState)
        w.wait(BaseState, lambda s: True, after=k)
        head = b'{"id":"p1","stamp_ns":1,"seq":0,"cmd":"path","client":"task","segments":'
        one = b'{"delta_mm":[0,0,1],"speed_mm_s":8}'
        e = raw_error(session, keys.base_cmd, head + b"[" + b",".join([one] * 17) + b"]}")
        assert e.error.code == "invalid_message" and "$.segments" in e.error.message
        e = raw_error(session, keys.base_cmd, head + b"[" + one + b',{"delta_mm":[0,0,1e999],"speed_mm_s":8}]}')
        assert e.error.code == "invalid_message" and "$.segments[1].delta_mm" in e.error.message
        e = raw_error(session, keys.base_cmd, head + b'[{"delta_mm":[0,0,NaN],"speed_mm_s":8}]}')
        assert e.error.code == "malformed"
        e = raw_error(session, keys.base_cmd, head + b"[" + one + b',{"delta_mm":[0,0,1],"speed_mm_s":0}]}')
        assert e.error.code == "invalid_message" and "$.segments[1].speed_mm_s" in e.error.message
        e = raw_error(session, keys.base_cmd, head + b'[{"delta_mm":[0,0,1],"speed_mm_s":8,"warp":1}]}')
        assert e.error.code == "invalid_message" and "warp" in e.error.message
        e = raw_error(session, keys.base_cmd, head + b"[]}")
        assert e.error.code == "invalid_message" and "$.segments" in e.error.message
        err = c.reject(BaseCmd.PATH, "bad_request", segments=segments(seg(1.0, 8.0), seg(0.0, 8.0)))
        assert "segment 2" in err.message and "zero-length" in err.message
        err = c.reject(BaseCmd.PATH, "out_of_range", segments=segments(seg(1.0, 300.0)))
        assert "segment 1" in err.message and "max_move_speed_mm_s" in err.message
        err = c.reject(BaseCmd.PATH, "out_of_range", segments=segments(seg(100.0, 0.2), seg(1.0, 8.0)))
        assert "max_motion_s" in err.message
        err = c.reject(BaseCmd.PATH, "out_of_range", segments=segments(seg(100.0, 50.0), seg(100.0, 50.0)))
        assert "segment 2" in err.message and "travel" in err.message  # checked by the stage controller
        c.reject(BaseCmd.PATH, "bad_request")
        c.reject(BaseCmd.PATH, "bad_request", segments=segments(seg(1.0, 8.0)), delta_mm=[0.0, 0.0, 1.0])
        c.reject(BaseCmd.MOVE, "bad_request", delta_mm=[0.0, 0.0, 1.0], segments=segments(seg(1.0, 8.0)))
        c.reject(BaseCmd.GOTO, "bad_request", station="home", segments=segments(seg(1.0, 8.0)))
        c.reject(BaseCmd.PATH, "no_client", client="ghost", segments=segments(seg(1.0, 8.0)))
        assert c(BaseCmd.STATUS).status is BaseStatus.IDLE
        states = still(w, k, cycles=5)
        assert states[-1].offset_mm == [0.0, 0.0, 0.0]
