"""The stage's servo motion: setpoint intake (Zenoh callback), checks, the per-cycle limits and the setpoint deadman."""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from services.common.bus import RequestFailed
from services.common.messages import CodecError, decode
from services.common.runtime import ThrottledLog
from services.interfaces.platform import BaseRequest, BaseServo

from .backends import Servo
from .config import PlatformParams

log = logging.getLogger(__name__)

MAX_SETPOINT_BYTES = 1_024  # a BaseServo is ~200 bytes
FINAL_MM = 0.005  # the last step onto a wall of the box is taken at once (an exponential approach never ends)
QUEUE = 64  # samples held between two control cycles (one or two arrive per cycle at 50 Hz)
Vec = tuple[float, float, float]


class SetpointIntake:
    """`<prefix>/base/servo` samples: the Zenoh callback only records (receive time, bytes); the control thread
    decodes and checks them (`take`). A deque's append and popleft are atomic: no lock on the hot path."""

    def __init__(self, monotonic: Callable[[], float]) -> None:
        self._now = monotonic
        self._q: deque[tuple[float, bytes]] = deque(maxlen=QUEUE)
        self.received = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.received += 1
        self._q.append((self._now(), sample.payload.to_bytes()[:MAX_SETPOINT_BYTES + 1]))

    def take(self) -> list[tuple[float, bytes]]:
        items = []
        while self._q:
            items.append(self._q.popleft())
        return items


def servo_limits(req: BaseRequest, p: PlatformParams) -> tuple[float, float]:
    """(speed cap mm/s, travel box half-width mm) of a servo request, checked; raises RequestFailed."""
    if (req.station, req.delta_mm, req.segments) != (None, None, None):
        raise RequestFailed("bad_request", "servo takes `speed_mm_s` and `travel_mm` only (no station, delta_mm, "
                            "segments); the setpoints come on base/servo")
    speed = p.servo_max_speed_mm_s if req.speed_mm_s is None else req.speed_mm_s
    travel = p.servo_max_travel_mm if req.travel_mm is None else req.travel_mm
    if speed > p.servo_max_speed_mm_s:
        raise RequestFailed("out_of_range", f"servo: speed {speed} mm/s above servo_max_speed_mm_s "
                            f"{p.servo_max_speed_mm_s}")
    if travel > p.servo_max_travel_mm:
        raise RequestFailed("out_of_range", f"servo: travel {travel} mm above servo_max_travel_mm "
                            f"{p.servo_max_travel_mm}")
    return speed, travel


def start_run(req: BaseRequest, p: PlatformParams, offset_mm: list[float], now: float) -> ServoRun:
    """The run of an accepted servo request, holding `offset_mm` (where the stage is) until its first setpoint."""
    if req.wait:
        raise RequestFailed("bad_request", "servo runs until stopped: it cannot be waited for (wait=false)")
    assert req.client is not None  # checked by the caller
    speed, travel = servo_limits(req, p)
    return ServoRun(req.id, req.client, (offset_mm[0], offset_mm[1], offset_mm[2]), speed, travel,
                    p.servo_timeout_s, 1.0 / p.rate_hz, p.servo_wall_s, now)


@dataclass
class ServoRun:
    """One running servo motion: its limits, the newest setpoint, what was applied, the setpoint deadman."""

    cmd_id: str
    client: str
    start_mm: Vec
    speed_mm_s: float
    travel_mm: float
    timeout_s: float
    cycle_s: float  # the control period: extrapolation and the deadman's stall correction
    wall_s: float  # the approach to a wall of the box (command)
    started: float  # monotonic
    applied: Vec = (0.0, 0.0, 0.0)
    setpoint: BaseServo | None = None
    rx: float = 0.0  # monotonic receive time of `setpoint` (the start, before the first)
    last_cycle: float | None = None
    limited: bool = False
    silent_s: float = 0.0
    used: int = 0  # setpoints taken
    dropped: dict[str, int] = field(default_factory=dict)
    max_gap_s: float = 0.0  # between two setpoints' arrivals

    def __post_init__(self) -> None:
        self.applied = self.start_mm
        self.rx = self.started

    # --- setpoints ------------------------------------------------------------------------------
    def offer(self, rx: float, sp: BaseServo) -> str | None:
        """Take a decoded setpoint, or return why it is dropped (the newest of this run's wins)."""
        if sp.client != self.client:
            return f"client {sp.client!r}, servo {self.cmd_id} belongs to {self.client!r}"
        if sp.cmd_id != self.cmd_id:
            return f"cmd_id {sp.cmd_id!r}, the running servo is {self.cmd_id!r}"
        if not all(math.isfinite(v) for v in (*sp.target_mm, *sp.velocity_mm_s)):
            return "non-finite target or velocity"
        if self.setpoint is not None and sp.seq <= self.setpoint.seq:
            return f"seq {sp.seq} not newer than {self.setpoint.seq}"
        if self.setpoint is not None:
            self.max_gap_s = max(self.max_gap_s, rx - self.rx)
        self.setpoint, self.rx = sp, rx
        self.used += 1
        return None

    def drop(self, why: str) -> None:
        key = why.split(" ", 1)[0]
        self.dropped[key] = self.dropped.get(key, 0) + 1

    # --- the cycle ------------------------------------------------------------------------------
    def deadman(self, now: float) -> str | None:
        """The setpoint deadman: None while the newest setpoint is fresh enough, else why the servo stops."""
        silent = self.silence(now)
        if silent is None:
            return None
        return f"no setpoint on base/servo for {silent:.3f} s (servo_timeout_s {self.timeout_s})"

    def silence(self, now: float) -> float | None:
        """The setpoint deadman's silence (s) once above the timeout, else None. Counted only while this
        loop runs, as services/common/deadman.Deadman does: a gap between two cycles longer than two
        periods (the whole process stalled, it could not have heard a setpoint either) counts two periods."""
        cap = 2.0 * self.cycle_s
        age = now - self.rx
        gap = cap if self.last_cycle is None else now - self.last_cycle
        self.silent_s = age if age < gap else self.silent_s + min(gap, cap)
        self.silent_s = min(self.silent_s, age)
        return self.silent_s if self.silent_s > self.timeout_s else None

    def command(self, now: float) -> Servo:
        """This cycle's backend setpoint: the newest setpoint moved on along its velocity since it arrived
        (at most two cycles), inside the travel box, its step from the last one within speed x dt, its
        velocity within the speed, and slowed toward a wall of the box (`wall_s`); `limited` when a limit
        changed it."""
        dt = self.cycle_s if self.last_cycle is None else min(max(now - self.last_cycle, 0.0), 2.0 * self.cycle_s)
        self.last_cycle = now
        vel = [0.0, 0.0, 0.0]
        want = list(self.start_mm)
        if self.setpoint is not None:
            ahead = min(max(now - self.rx, 0.0), 2.0 * self.cycle_s)
            vel = [float(u) for u in self.setpoint.velocity_mm_s]
            want = [x + u * ahead for x, u in zip(self.setpoint.target_mm, vel, strict=True)]
        lo = [x - self.travel_mm for x in self.start_mm]
        hi = [x + self.travel_mm for x in self.start_mm]
        asked = (list(want), list(vel))
        want = [min(max(x, a), b) for x, a, b in zip(want, lo, hi, strict=True)]
        step = [x - p for x, p in zip(want, self.applied, strict=True)]
        dist = math.hypot(*step)
        if dist > self.speed_mm_s * dt + 1e-9:
            # The target moves at the cap toward the setpoint: that is its velocity too.
            step = [d * self.speed_mm_s * dt / dist for d in step]
            vel = [d / dt for d in step] if dt > 0.0 else [0.0, 0.0, 0.0]
        for i in range(3):
            # Toward a wall, the target slows to (distance left) / wall_s: a stage controller that moves its
            # target on along the velocity for up to wall_s between setpoints never passes the wall.
            room = hi[i] - self.applied[i] if step[i] > 0.0 else self.applied[i] - lo[i]
            most = max(room * dt / self.wall_s, room if room <= FINAL_MM else 0.0)
            step[i] = min(max(step[i], -most), most)
            x = self.applied[i] + step[i]
            room = hi[i] - x if vel[i] > 0.0 else x - lo[i]
            vel[i] = math.copysign(min(abs(vel[i]), max(room, 0.0) / self.wall_s), vel[i])
        speed = math.hypot(*vel)
        if speed > self.speed_mm_s:
            vel = [u * self.speed_mm_s / speed for u in vel]
        applied = [p + d for p, d in zip(self.applied, step, strict=True)]
        self.limited = any(abs(a - b) > 1e-9 for a, b in zip([*applied, *vel], [*asked[0], *asked[1]], strict=True)) \
            if self.setpoint is not None else False
        self.applied = (applied[0], applied[1], applied[2])
        return Servo(self.applied, (vel[0], vel[1], vel[2]), self.speed_mm_s)

    def state_fields(self) -> dict[str, Any]:
        """base/state's servo fields: the setpoint applied this cycle, the seq it came from, limited or not."""
        return {"servo_target_mm": [round(x, 6) for x in self.applied],
                "servo_seq": None if self.setpoint is None else self.setpoint.seq, "servo_limited": self.limited}

    def summary(self) -> str:
        dropped = ", ".join(f"{n} {k}" for k, n in sorted(self.dropped.items())) or "none"
        return (f"{self.used} setpoints, largest gap {self.max_gap_s * 1e3:.0f} ms, dropped: {dropped}")


class SetpointSorter:
    """Decodes the intake's samples on the control thread and hands each to the running servo (or drops it,
    counted and warned at most once a second)."""

    def __init__(self) -> None:
        self.dropped = 0
        self._warn = ThrottledLog(log, "servo setpoint dropped", level=logging.WARNING)

    def sort(self, items: list[tuple[float, bytes]], run: ServoRun | None) -> None:
        for rx, payload in items:
            why: str | None
            if len(payload) > MAX_SETPOINT_BYTES:
                why = f"oversize sample ({len(payload)} bytes)"
            else:
                try:
                    sp = decode(payload, BaseServo)
                except CodecError as exc:
                    why = f"undecodable: {exc}"
                else:
                    why = "no servo running" if run is None else run.offer(rx, sp)
            if why is not None:
                self.dropped += 1
                if run is not None:
                    run.drop(why)
                self._warn(why)
