"""A base-stage motion request (goto, move, path) checked and turned into its backend command. Pure."""

from __future__ import annotations

import math

from services.common.bus import RequestFailed
from services.interfaces.platform import MAX_SEGMENTS, MIN_SEGMENT_MM, BaseCmd, BaseRequest

from .backends import Goto, Move, Path
from .config import PlatformParams


def motion_command(req: BaseRequest, p: PlatformParams) -> Goto | Move | Path:
    """The backend command of a goto/move/path request, checked; raises RequestFailed (nothing moves)."""
    if req.cmd is BaseCmd.GOTO:
        if req.station is None or (req.delta_mm, req.speed_mm_s, req.segments) != (None, None, None):
            raise RequestFailed("bad_request", "goto takes `station` only (no delta_mm, speed_mm_s, segments)")
        return Goto(req.station)
    if req.cmd is BaseCmd.MOVE:
        if req.delta_mm is None or req.station is not None or req.segments is not None:
            raise RequestFailed("bad_request", "move takes `delta_mm` (robot base axes) and no station or segments")
        speed = p.move_speed_mm_s if req.speed_mm_s is None else req.speed_mm_s
        d = _vec(req.delta_mm)
        _check_speed(p, speed, "move")
        _check_duration(p, math.hypot(*d) / speed, f"move of {math.hypot(*d):.1f} mm at {speed} mm/s")
        return Move(d, speed)
    if req.segments is None or req.delta_mm is not None or req.station is not None or req.speed_mm_s is not None:
        raise RequestFailed("bad_request", f"path takes `segments` (1..{MAX_SEGMENTS} of {{delta_mm, speed_mm_s}})"
                            " only (no station, delta_mm or speed_mm_s)")
    segments = []
    total_mm = total_s = 0.0
    for i, seg in enumerate(req.segments, 1):
        d = _vec(seg.delta_mm)
        length = math.hypot(*d)
        if length < MIN_SEGMENT_MM:
            raise RequestFailed("bad_request", f"path segment {i}: delta_mm {list(d)} is shorter than "
                                f"{MIN_SEGMENT_MM} mm (a zero-length segment)")
        _check_speed(p, seg.speed_mm_s, f"path segment {i}")
        segments.append((d, seg.speed_mm_s))
        total_mm += length
        total_s += length / seg.speed_mm_s
    _check_duration(p, total_s, f"path of {len(segments)} segments, {total_mm:.1f} mm")
    return Path(tuple(segments))


def _check_speed(p: PlatformParams, speed: float, what: str) -> None:
    if speed > p.max_move_speed_mm_s:
        raise RequestFailed("out_of_range", f"{what}: speed {speed} mm/s above max_move_speed_mm_s "
                            f"{p.max_move_speed_mm_s}")


def _check_duration(p: PlatformParams, seconds: float, what: str) -> None:
    # The constant-speed time, a lower bound of the profiled one (the ramps add a little).
    if seconds > p.max_motion_s:
        raise RequestFailed("out_of_range", f"{what} would take {seconds:.0f} s, above max_motion_s "
                            f"{p.max_motion_s}")


def _vec(v: list[float]) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])
