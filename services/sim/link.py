"""The simulated stage controller: serves its host's link requests and stops by itself when the host is silent."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from services.interfaces.sim_stage import SimStageCmd, SimStageReply, SimStageRequest

from .stage import BaseStage, StageError

log = logging.getLogger(__name__)


class StageLink:
    """What a real stage controller does, for the simulated stage (docs/motor-protocol.md, "Stage controller").

    Every request from the host is a keepalive. `check()` runs every physics step: a stage that moves while
    the host has been silent for more than `timeout_s` stops and latches `fault` (the host must `clear` it,
    so a motion is never resumed by a host that comes back). `estop` latches until `clear` too. Times are
    local monotonic receive times. Not thread-safe: the simulator calls it under its world lock.
    """

    def __init__(self, stage: BaseStage, timeout_s: float, boot_ns: int,
                 monotonic: Callable[[], float] = time.monotonic, cycle_s: float | None = None) -> None:
        self.stage = stage
        self.timeout_s = timeout_s
        self.cap_s = None if cycle_s is None else 2.0 * cycle_s  # see check()
        self._last_check: float | None = None
        self._silent = 0.0
        self.boot_ns = boot_ns
        self._now = monotonic
        self.last_rx: float | None = None
        self.estop = False
        self.fault: str | None = None
        self.requests = 0

    def heard(self, rx: float) -> None:
        """A request arrived at monotonic time `rx` (called on arrival, before it is handled)."""
        if self.last_rx is None or rx > self.last_rx:
            self.last_rx = rx

    def handle(self, req: SimStageRequest, stamp_ns: int, seq: int) -> SimStageReply:
        """Apply one request; refusals raise StageError (the caller turns them into error replies)."""
        self.heard(self._now())
        self.requests += 1
        duration = 0.0
        cmd = req.cmd
        if cmd in (SimStageCmd.GOTO, SimStageCmd.MOVE, SimStageCmd.PATH, SimStageCmd.SERVO):
            if self.estop:
                raise StageError("estop", "the stage controller's e-stop is latched: send clear first")
            if self.fault is not None:
                raise StageError("fault", f"the stage controller has a latched fault ({self.fault}): clear first")
            if cmd is SimStageCmd.SERVO:
                if req.target_mm is None or req.speed_mm_s is None or (req.station, req.delta_mm, req.segments) \
                        != (None, None, None):
                    raise StageError("bad_request", "servo needs target_mm and speed_mm_s (velocity_mm_s "
                                     "optional), no station, delta_mm or segments")
                starting = not self.stage.servoing
                self.stage.servo(req.target_mm, req.velocity_mm_s or [0.0, 0.0, 0.0], req.speed_mm_s)
                if starting:
                    log.info("stage: servo mode at %.0f mm/s", req.speed_mm_s)
            elif cmd is SimStageCmd.GOTO:
                if req.station is None:
                    raise StageError("bad_request", "goto needs station")
                duration = self.stage.goto(req.station)
                log.info("stage: goto %s (%.2f s)", req.station, duration)
            elif cmd is SimStageCmd.PATH:
                if req.segments is None or req.delta_mm is not None or req.station is not None:
                    raise StageError("bad_request", "path needs segments (robot base axes), no delta_mm or station")
                duration = self.stage.path([(s.delta_mm, s.speed_mm_s) for s in req.segments])
                log.info("stage: path of %d segments (%.2f s)", len(req.segments), duration)
            else:
                if req.delta_mm is None:
                    raise StageError("bad_request", "move needs delta_mm (robot base axes)")
                duration = self.stage.move(req.delta_mm, req.speed_mm_s)
        elif cmd is SimStageCmd.STOP:
            self.stage.stop()  # decelerates within the limits (category 2); `moving` until at rest
        elif cmd is SimStageCmd.ESTOP:
            self.stage.halt()
            if not self.estop:
                log.error("stage: e-stop latched by the host")
            self.estop = True
        elif cmd is SimStageCmd.CLEAR:
            self.estop = False
            self.fault = None
        return self.reply(req.id, stamp_ns, seq, duration)

    def reply(self, rid: str, stamp_ns: int, seq: int, duration_s: float = 0.0) -> SimStageReply:
        st = self.stage
        return SimStageReply(
            id=rid, stamp_ns=stamp_ns, seq=seq, station=st.name,
            offset_mm=[round(float(v), 6) for v in st.offset()],
            velocity_mm_s=[round(float(v), 6) for v in st.velocity()], moving=st.moving,
            duration_s=duration_s, estop=self.estop, fault=self.fault, link_timeout_s=self.timeout_s,
            boot_ns=self.boot_ns,
        )

    def check(self) -> str | None:
        """The controller side of the deadman; returns an event text when it stopped the stage."""
        if not self.stage.moving or self.fault is not None:
            return None  # at rest, or already stopping after a latched fault
        now = self._now()
        prev, self._last_check = self._last_check, now
        silent = None if self.last_rx is None else now - self.last_rx
        if silent is not None and self.cap_s is not None:
            # As services/common/deadman.Deadman: silence counts only while this controller runs, so a
            # stall of the whole machine (this process included) is not read as a silent host.
            gap = self.cap_s if prev is None else now - prev
            self._silent = silent if silent < gap else self._silent + min(gap, self.cap_s)
            silent = min(self._silent, silent)
        if silent is not None and silent <= self.timeout_s:
            return None
        self.stage.stop()  # STOP's ramp, then hold
        shown = "ever" if silent is None else f"{silent:.3f} s"
        self.fault = f"link timeout: no request from the host for {shown} while moving (limit {self.timeout_s} s)"
        log.error("stage stopped by itself: %s", self.fault)
        return f"stage stopped: {self.fault}"
