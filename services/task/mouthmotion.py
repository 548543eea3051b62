"""The mouth's motion for control: a constant-acceleration Kalman filter on tracked positions, and its feed (pure)."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Annotated

import msgspec
import numpy as np

from services.interfaces.toolhead import TrackState

if TYPE_CHECKING:
    from .context import RunContext
    from .world import History, World

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
Secs = Annotated[float, msgspec.Meta(gt=0.0, le=5.0)]


class MouthTracking(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[sample.tracking]`: the estimator of the mouth's position and velocity in the station frame
    (docs/task-machine.md, "Force regulation", derives the defaults)."""

    # The noise of the positions given to `update` (one axis' std): the tool head's filtered track.
    position_std_mm: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 0.3
    # White-jerk density of the constant-acceleration model: larger follows a flinch sooner, passes more noise.
    jerk_psd_mm2_s5: Annotated[float, msgspec.Meta(gt=0.0, le=1e9)] = 500.0
    # The first update's velocity and acceleration uncertainty (a new track knows only where the mouth is).
    initial_velocity_std_mm_s: Annotated[float, msgspec.Meta(gt=0.0, le=1000.0)] = 20.0
    initial_accel_std_mm_s2: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)] = 50.0
    # Outlier gate: a position more than gate_sigma (chi-square on 3 axes) AND more than gate_min_mm off the
    # prediction is rejected; reacquire consecutive rejections that agree (within gate_min_mm) restart the track.
    gate_sigma: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 4.0
    gate_min_mm: Annotated[float, msgspec.Meta(gt=0.0, le=50.0)] = 4.0
    reacquire: Annotated[int, msgspec.Meta(ge=1, le=100)] = 3
    # No estimate before this many accepted updates of a (re)started track (its velocity is not known yet).
    min_updates: Annotated[int, msgspec.Meta(ge=1, le=100)] = 3
    # The estimate is extrapolated (constant acceleration) at most this far past the last update; held beyond.
    max_predict_s: Secs = 0.15
    # No update for longer than this (against the estimate's time): no estimate (None).
    max_age_s: Secs = 0.3


def _predict_cov(p: list[list[float]], dt: float, q: float) -> list[list[float]]:
    """F P F^T + Q for the constant-acceleration model with white jerk of density q over dt."""
    f = ((1.0, dt, 0.5 * dt * dt), (0.0, 1.0, dt), (0.0, 0.0, 1.0))
    fp = [[sum(f[i][k] * p[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    fpf = [[sum(fp[i][k] * f[j][k] for k in range(3)) for j in range(3)] for i in range(3)]
    d2, d3, d4, d5 = dt**2, dt**3, dt**4, dt**5
    qm = ((d5 / 20, d4 / 8, d3 / 6), (d4 / 8, d3 / 3, d2 / 2), (d3 / 6, d2 / 2, dt))
    return [[fpf[i][j] + q * qm[i][j] for j in range(3)] for i in range(3)]


def _advance(x: list[float], dt: float) -> list[float]:
    return [x[0] + x[1] * dt + 0.5 * x[2] * dt * dt, x[1] + x[2] * dt, x[2]]


class MouthMotion:
    """Position and velocity of the mouth (station frame, mm) from its tracked positions, at a later time.

    Three axes with one model and one noise, updated together: they share one covariance (exactly). The same
    updates in the same order give the same estimates (replay). Deterministic, no clock: `update` and
    `estimate` take the message stamps.
    """

    def __init__(self, cfg: MouthTracking) -> None:
        self.cfg = cfg
        self._r = cfg.position_std_mm**2
        self.updates = 0  # accepted since the (re)start
        self.rejected = 0  # by the gate, in total
        self.restarts = 0
        self._stamp_ns: int | None = None
        self._x: list[list[float]] = []  # per axis (position, velocity, acceleration) at _stamp_ns
        self._p: list[list[float]] = []
        self._pending: list[tuple[int, Vec3]] = []  # consecutive rejections

    def reset(self) -> None:
        """Forget the track (e.g. when the tool head says it is lost)."""
        self._stamp_ns = None
        self.updates = 0
        self._pending.clear()

    def _start(self, stamp_ns: int, z: Vec3) -> None:
        cfg = self.cfg
        self._stamp_ns = stamp_ns
        self._x = [[zi, 0.0, 0.0] for zi in z]
        self._p = [[self._r, 0.0, 0.0], [0.0, cfg.initial_velocity_std_mm_s**2, 0.0],
                   [0.0, 0.0, cfg.initial_accel_std_mm_s2**2]]
        self.updates = 1
        self._pending.clear()

    def update(self, stamp_ns: int, position_mm: Vec3) -> bool:
        """One tracked position of the mouth (station frame, mm) at stamp_ns; False when not used (not after
        the last update, not finite, or rejected by the gate)."""
        cfg = self.cfg
        z = (float(position_mm[0]), float(position_mm[1]), float(position_mm[2]))
        if not all(math.isfinite(v) for v in z):
            return False
        if self._stamp_ns is None or stamp_ns - self._stamp_ns > cfg.max_age_s * 1e9:
            self._start(stamp_ns, z)  # the first, or after a gap: a new track
            return True
        if stamp_ns <= self._stamp_ns:
            return False
        dt = (stamp_ns - self._stamp_ns) * 1e-9
        p = _predict_cov(self._p, dt, cfg.jerk_psd_mm2_s5)
        x = [_advance(xi, dt) for xi in self._x]
        s = p[0][0] + self._r
        r = [zi - xi[0] for zi, xi in zip(z, x, strict=True)]
        r2 = sum(ri * ri for ri in r)
        if r2 / s > 3.0 * cfg.gate_sigma**2 and r2 > cfg.gate_min_mm**2:
            self.rejected += 1
            if self._pending and math.dist(self._pending[-1][1], z) > cfg.gate_min_mm:
                self._pending.clear()  # rejections that disagree never restart it
            self._pending.append((stamp_ns, z))
            if len(self._pending) >= cfg.reacquire:
                log.info("mouth track restarted after %d agreeing rejections", len(self._pending))
                self.restarts += 1
                self._start(stamp_ns, z)
            return False
        self._pending.clear()
        k = [p[0][0] / s, p[1][0] / s, p[2][0] / s]
        self._x = [[xi[j] + k[j] * ri for j in range(3)] for xi, ri in zip(x, r, strict=True)]
        self._p = [[p[i][j] - k[i] * p[0][j] for j in range(3)] for i in range(3)]
        self._stamp_ns = stamp_ns
        self.updates += 1
        return True

    def estimate(self, t_ns: int) -> tuple[Vec3, Vec3] | None:
        """(position mm, velocity mm/s) at t_ns, station frame; None with no track, before min_updates, or
        when the last update is older than max_age_s. Extrapolated at most max_predict_s past the last update
        (held there beyond); a time before the last update is the filtered state taken back to it."""
        cfg = self.cfg
        if self._stamp_ns is None or self.updates < cfg.min_updates:
            return None
        h = (t_ns - self._stamp_ns) * 1e-9
        if h > cfg.max_age_s:
            return None
        h = max(-cfg.max_predict_s, min(cfg.max_predict_s, h))
        xs = [_advance(xi, h) for xi in self._x]
        return (xs[0][0], xs[1][0], xs[2][0]), (xs[0][1], xs[1][1], xs[2][1])

    @property
    def velocity_std_mm_s(self) -> float:
        """One axis' std of the filtered velocity at the last update (the model's own figure)."""
        return math.sqrt(self._p[1][1]) if self._p else math.inf


def offset_at(hist: History, stamp_ns: int, station: str) -> np.ndarray | None:
    """The stage offset at `stamp_ns` from base/state: linear between the states around it (the newest
    when it is later than all, the oldest kept when earlier); None without a state at `station`."""
    later = None
    for i in range(len(hist) - 1, -1, -1):
        s = hist[i]
        if s.station != station:
            continue
        if s.stamp_ns <= stamp_ns:
            o = np.asarray(s.offset_mm, dtype=float)
            if later is None or later.stamp_ns == s.stamp_ns:
                return o
            f = (stamp_ns - s.stamp_ns) / (later.stamp_ns - s.stamp_ns)
            return o + f * (np.asarray(later.offset_mm, dtype=float) - o)
        later = s
    return None if later is None else np.asarray(later.offset_mm, dtype=float)


class MouthFeed:
    """The tracked bite block in the station frame, fed to MouthMotion in order, up to each cycle's time.

    A cycle at stamp t takes the tracks published by t - track_margin_s: which ones depends on stamps only
    (tracks come from one publisher, in order), not on when they arrived against the force readings. Each
    track's pose is taken back to its exposure (the tool head predicted it to its publish time with its own
    velocity) and moved by the stage offset at that exposure (base/state): the station-frame position."""

    def __init__(self, r: RunContext, since_ns: int) -> None:
        sp = r.params.sample
        assert r.mouth is not None
        self.motion = MouthMotion(sp.tracking)
        self.object_id, self.station = sp.object_id, r.mouth.station
        self.margin_ns = round(sp.servo.track_margin_s * 1e9)
        self.since_ns = since_ns
        self.lost = False  # the newest track taken says `lost`
        self.used = 0
        self.lost_ns: int | None = None  # the stamp of the first `lost` track of the newest loss
        self._sum, self._n = np.zeros(3), 0  # the positions used: their mean is the sway's centre
        self._seen = 0

    def estimate(self, w: World, t_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        cutoff = t_ns - self.margin_ns
        for n, tr in w.track_hist.after(self._seen):
            if tr.stamp_ns > cutoff:
                break
            self._seen = n
            if tr.object_id != self.object_id or tr.stamp_ns < self.since_ns:
                continue
            if tr.state == TrackState.LOST:
                if not self.lost:
                    self.motion.reset()
                    self.lost_ns = tr.stamp_ns
                self.lost = True
                continue
            self.lost = False
            off = offset_at(w.base_hist, tr.measured_stamp_ns, self.station)
            if off is None:
                continue
            h = (tr.stamp_ns - tr.measured_stamp_ns) * 1e-9
            p = np.array([tr.pose_base[3], tr.pose_base[7], tr.pose_base[11]]) - np.asarray(tr.velocity_mm_s) * h
            q = p + off
            if self.motion.update(tr.measured_stamp_ns, (float(q[0]), float(q[1]), float(q[2]))):
                self.used += 1
                self._sum, self._n = self._sum + q, self._n + 1
        est = None if self.lost else self.motion.estimate(t_ns)
        return None if est is None else (np.asarray(est[0]), np.asarray(est[1]))


    def centre(self) -> np.ndarray | None:
        """The mean of the positions used (since the insertion began: 4-5 s, more than a 0.3 Hz sway's period):
        where to hold without a track (the last position seen can be a whole sway off, the centre at most half)."""
        return self._sum / self._n if self._n else None

    def why(self) -> str:
        """Why there is no estimate, for the notes: tracks used, the newest loss."""
        if self.lost and self.lost_ns is not None:
            return (f"{self.used} tracked positions used since the insertion began, then the tool head lost it "
                    f"(at stamp {self.lost_ns}: the marker leaves the tip camera's view this deep)")
        return f"{self.used} tracked positions used since the insertion began; [vision.tracking] enabled?"
