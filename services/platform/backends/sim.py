"""The simulator's stage over `<prefix>/sim/stage/cmd`: one exchange per control cycle (commands or keepalive)."""

from __future__ import annotations

import logging

import zenoh

from services.common.messages import CodecError, ErrorReply, decode, encode
from services.interfaces.platform import BaseSegment
from services.interfaces.sim_stage import SimStageCmd, SimStageReply, SimStageRequest
from services.platform.config import SimBackendConfig

from . import BackendContext, Goto, Move, Path, Refused, Servo, StageBackend, StageCommand, StageReading, Stop

log = logging.getLogger(__name__)

# Error codes with which the simulated controller refuses a command (nothing started); any other error,
# no reply or an undecodable reply is a failed exchange.
REFUSALS = {"unknown_station", "out_of_range", "busy", "estop", "fault", "bad_request"}


class LinkFailed(RuntimeError):
    pass


class SimStageBackend(StageBackend):
    """The platform is the host of the simulated stage controller (services/sim/link.py).

    Every cycle sends one request, so the controller hears its host every period; it stops by itself when
    the host is silent for its link timeout. `max_failures` failed exchanges in a row latch "link lost";
    a changed `boot_ns` (the simulator restarted) latches "restarted". Both hold until `clear_fault`.
    """

    def __init__(self, cfg: SimBackendConfig, ctx: BackendContext) -> None:
        self.cfg = cfg
        self.session: zenoh.Session = ctx.session
        self.key = ctx.keys.sim_stage_cmd
        self.enabled = False
        self.failures = 0
        self.fault: str | None = None
        self.boot_ns: int | None = None
        self.last = StageReading(station="unknown", offset_mm=[0.0] * 3, velocity_mm_s=[0.0] * 3, moving=False,
                                 enabled=False, connected=False)
        self._fresh = False
        self._n = 0
        self.stats = {"exchanges": 0, "failures": 0, "refused": 0}

    # --- the link -------------------------------------------------------------------------------
    def _exchange(self, cmd: SimStageCmd, **kw: object) -> SimStageReply:
        self._n += 1
        req = SimStageRequest(id=f"p{self._n}", stamp_ns=0, seq=self._n, cmd=cmd, **kw)  # type: ignore[arg-type]
        self.stats["exchanges"] += 1
        try:
            rep = self._get(req)
        except LinkFailed as exc:
            self._failed(str(exc))
            raise
        self.failures = 0
        self._update(rep)
        return rep

    def _get(self, req: SimStageRequest) -> SimStageReply:
        replies = self.session.get(self.key, payload=encode(req), timeout=self.cfg.reply_timeout_s,
                                   consolidation=zenoh.ConsolidationMode.NONE)
        for r in replies:
            if r.ok is not None:
                try:
                    return decode(r.ok.payload.to_bytes(), SimStageReply)
                except CodecError as exc:
                    raise LinkFailed(f"undecodable reply: {exc}") from exc
            assert r.err is not None
            try:
                e = decode(r.err.payload.to_bytes(), ErrorReply)
            except CodecError:
                raise LinkFailed(f"undecodable error reply: {r.err.payload.to_string()[:200]}") from None
            if e.error.code in REFUSALS:
                self.stats["refused"] += 1
                self.failures = 0
                raise Refused(e.error.code, e.error.message)
            raise LinkFailed(f"{e.error.code}: {e.error.message}")
        raise LinkFailed(f"no reply within {self.cfg.reply_timeout_s * 1e3:.0f} ms")

    def _failed(self, why: str) -> None:
        self.failures += 1
        self.stats["failures"] += 1
        if self.failures >= self.cfg.max_failures and self.boot_ns is not None and self.fault is None:
            self.fault = f"sim stage link lost: {self.failures} failed exchanges, last: {why}"
            log.error("%s", self.fault)
        elif self.failures < self.cfg.max_failures:
            log.warning("sim stage exchange failed (%d/%d): %s", self.failures, self.cfg.max_failures, why)
        if self.failures >= self.cfg.max_failures:
            self.last.connected = False
            self.last.fault = self.fault
            self.last.info = dict(self.stats)

    def _update(self, rep: SimStageReply) -> None:
        if self.boot_ns is None:
            self.boot_ns = rep.boot_ns
            log.info("sim stage controller reached (link timeout %.3f s)", rep.link_timeout_s)
        elif rep.boot_ns != self.boot_ns:
            self.boot_ns = rep.boot_ns
            self.fault = self.fault or "the stage controller restarted"
            log.error("sim stage controller restarted: holding until clear_fault")
        ctl_fault = rep.fault or ("e-stop latched in the stage controller" if rep.estop else None)
        self.last = StageReading(
            station=rep.station, offset_mm=list(rep.offset_mm), velocity_mm_s=list(rep.velocity_mm_s),
            moving=rep.moving, enabled=self.enabled, fault=self.fault or ctl_fault, connected=True,
            info=dict(self.stats),
        )
        self._fresh = True

    def _try(self, cmd: SimStageCmd) -> None:
        try:
            self._exchange(cmd)
        except (LinkFailed, Refused) as exc:
            log.debug("sim stage %s failed: %s", cmd, exc)

    # --- interface ------------------------------------------------------------------------------
    def failing(self) -> bool:
        return 0 < self.failures < self.cfg.max_failures

    def connect(self) -> None:
        self._try(SimStageCmd.STATUS)

    def disconnect(self) -> None:
        self._fresh = False

    def read_state(self) -> StageReading:
        if not self._fresh:
            self._try(SimStageCmd.STATUS)
        self._fresh = False
        return self.last

    def send_command(self, cmd: StageCommand) -> float:
        try:
            if isinstance(cmd, Goto):
                return self._exchange(SimStageCmd.GOTO, station=cmd.station).duration_s
            if isinstance(cmd, Move):
                return self._exchange(SimStageCmd.MOVE, delta_mm=list(cmd.delta_mm),
                                      speed_mm_s=cmd.speed_mm_s).duration_s
            if isinstance(cmd, Path):
                segs = [BaseSegment(delta_mm=list(d), speed_mm_s=v) for d, v in cmd.segments]
                return self._exchange(SimStageCmd.PATH, segments=segs).duration_s
            if isinstance(cmd, Servo):
                return self._exchange(SimStageCmd.SERVO, target_mm=list(cmd.target_mm),
                                      velocity_mm_s=list(cmd.velocity_mm_s), speed_mm_s=cmd.speed_mm_s).duration_s
            assert isinstance(cmd, Stop)
            self._exchange(SimStageCmd.STOP)
        except LinkFailed as exc:
            if isinstance(cmd, Stop):
                return 0.0  # the controller stops by itself when it stops hearing us
            raise Refused("unreachable", f"the stage controller did not answer: {exc}") from exc
        return 0.0

    def estop(self) -> None:
        self._try(SimStageCmd.ESTOP)

    def enable(self) -> None:
        self.enabled = True
        self._try(SimStageCmd.STATUS)

    def disable(self) -> None:
        self.enabled = False
        self._try(SimStageCmd.STOP)

    def clear_fault(self) -> None:
        saved, self.fault = self.fault, None
        self.failures = 0
        try:
            self._exchange(SimStageCmd.CLEAR)
        except (LinkFailed, Refused) as exc:
            self.fault = saved or f"clear failed: {exc}"
            self.last.fault = self.fault
