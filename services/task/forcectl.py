"""Force regulation along the mouth axis: a pure, deterministic discrete controller (no I/O, no clock, no threads)."""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Annotated

import msgspec

log = logging.getLogger(__name__)

Speed = Annotated[float, msgspec.Meta(gt=0.0, le=100.0)]
Force = Annotated[float, msgspec.Meta(gt=0.0, le=20.0)]
Dist = Annotated[float, msgspec.Meta(gt=0.0, le=50.0)]
Stiff = Annotated[float, msgspec.Meta(gt=0.0, le=50.0)]
Delay = Annotated[float, msgspec.Meta(ge=0.0, le=0.5)]


class ForceControl(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[sample.force_control]`: the regulator's setpoint, gains and limits (docs/task-machine.md, "Force
    regulation", derives the defaults)."""

    rate_hz: Annotated[float, msgspec.Meta(ge=50.0, le=500.0)] = 50.0
    setpoint_n: Force = 0.8
    # The seek (advance at seek_speed_mm_s relative to the tracked mouth) ends at the first force at or above this.
    contact_n: Force = 0.3
    # Contact is lost when the force stays below this for lost_after_s while regulating.
    lost_n: Force = 0.1
    lost_after_s: Annotated[float, msgspec.Meta(gt=0.0, le=5.0)] = 0.3
    # The wall stiffness the gains are designed for (the stiffest expected wall), and the loop's crossover there.
    design_stiffness_n_per_mm: Stiff = 3.0
    # The wall's stiffness is fitted (least squares, force on commanded depth) to the readings of the climb
    # from lost_n to the setpoint; the gains use it, clamped to [min_stiffness, design], from `fit_points` on.
    min_stiffness_n_per_mm: Stiff = 0.2
    fit_points: Annotated[int, msgspec.Meta(ge=3, le=100)] = 4
    bandwidth_rad_s: Annotated[float, msgspec.Meta(gt=0.0, le=50.0)] = 12.0
    # Proportional part, as a fraction of the integral gain's 1/bandwidth (a lead that damps the delayed loop).
    proportional_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.03
    # A second integrator's corner (rad/s; 0: off): v += Ki * this * integral of the error (a type 2 loop: a wall
    # moving at a steady speed leaves no steady force error, with no tracked mouth velocity).
    second_integral_rad_s: Annotated[float, msgspec.Meta(ge=0.0, le=10.0)] = 0.0
    # The share of the tracked mouth velocity fed forward (1: follow the mouth exactly).
    feedforward: Annotated[float, msgspec.Meta(ge=0.0, le=1.5)] = 1.0
    max_feedforward_mm_s: Speed = 25.0
    # A command moves the stage this much later: the mouth velocity fed forward is extrapolated this far ahead,
    # with the acceleration fitted (least squares) to the tracked velocities of the last accel_window_s.
    feedforward_lead_s: Delay = 0.04
    accel_window_s: Annotated[float, msgspec.Meta(gt=0.0, le=2.0)] = 0.06
    # The delay from a command to the stage moving (one platform cycle): the command history a force reading
    # is compared with (the prediction of the force the commands not yet seen in it will make).
    actuator_delay_s: Delay = 0.04
    seek_speed_mm_s: Speed = 4.0
    max_speed_mm_s: Speed = 30.0
    max_accel_mm_s2: Annotated[float, msgspec.Meta(gt=0.0, le=10_000.0)] = 1000.0
    # Travel relative to the tracked mouth: at most max_depth_mm deeper than the seek's start, and while in
    # contact never more than max_backoff_mm shallower than the first contact (then: lost contact).
    max_depth_mm: Dist = 22.0
    max_backoff_mm: Dist = 8.0
    # A force reading older than this (against the cycle time) is stale: retract.
    max_age_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.1
    retract_mm: Dist = 5.0
    retract_speed_mm_s: Speed = 20.0
    # The force's own rise (least squares over the last 3 readings, rising only) extrapolated this far past
    # the newest reading counts against the limit too: a wall coming at the swab (a flinch) is retracted from
    # before a reading reaches the limit. 0: off (the readings and the commanded travel only).
    trend_horizon_s: Delay = 0.0

    def __post_init__(self) -> None:
        if not self.lost_n < self.contact_n <= self.setpoint_n:
            raise ValueError(f"force_control needs lost_n {self.lost_n} < contact_n {self.contact_n} "
                             f"<= setpoint_n {self.setpoint_n}")
        if self.seek_speed_mm_s > self.max_speed_mm_s or self.retract_speed_mm_s > self.max_speed_mm_s:
            raise ValueError("force_control's seek and retract speeds must be within max_speed_mm_s")

    def check_window(self, force_min_n: float, force_max_n: float, force_limit_n: float) -> None:
        """The setpoint inside the sampling window, the window under the limit (the sample section's forces)."""
        if not force_min_n <= self.setpoint_n <= force_max_n < force_limit_n:
            raise ValueError(f"force_control.setpoint_n {self.setpoint_n} must lie in the window "
                             f"[{force_min_n}, {force_max_n}] below force_limit_n {force_limit_n}")
        if self.lost_n >= force_min_n:
            raise ValueError(f"force_control.lost_n {self.lost_n} must be below force_min_n {force_min_n}")


class Decision(enum.StrEnum):
    SEEK = "seek"  # advancing toward the wall, no contact yet
    REGULATE = "regulate"  # in contact, holding the setpoint
    RETRACT = "retract"  # latched: the force limit, a stale reading or the depth limit; back off at once
    LOST_CONTACT = "lost_contact"  # latched: no force for lost_after_s, or backed off past max_backoff_mm


@dataclass(frozen=True, slots=True)
class Reading:
    """One force reading: its value and the time it was measured (ns, the message clock)."""

    stamp_ns: int
    force_n: float


@dataclass(frozen=True, slots=True)
class Command:
    """One cycle's output: the axial depth setpoint (mm, + into the mouth, the caller's origin), its velocity."""

    t_ns: int
    depth_mm: float
    velocity_mm_s: float
    decision: Decision
    reason: str
    predicted_n: float  # the force expected once every command sent is seen (the regulated value)
    # The fed-forward mouth velocity of this cycle (mm/s): what a servo setpoint should carry (the platform moves
    # a setpoint on along it; along the law's jumpy velocity_mm_s it overshoots: docs/task-machine.md).
    feedforward_mm_s: float = 0.0


class ForceRegulator:
    """The control law, one `step` per cycle at `rate_hz`; same inputs in the same order, same commands.

    Velocity form: v = ff * v_mouth + Ki (F* - F^) + Kp d(F* - F^)/dt, with F^ the latest reading advanced by
    the stiffness times the relative travel commanded since the stage made it (a Smith predictor on the
    command history), Ki = bandwidth / stiffness (fitted on the climb to the setpoint, at most the design
    value), Kp = proportional_s * Ki, v_mouth the tracked mouth velocity extrapolated by the actuator delay.
    The depth is the integrator: clamping it to the travel range and the speed and acceleration limits is the
    anti-windup. The force limit is checked on every reading (and on F^) before anything else.
    """

    def __init__(self, cfg: ForceControl, force_limit_n: float, start_ns: int, depth_mm: float = 0.0) -> None:
        if not cfg.setpoint_n < force_limit_n:
            raise ValueError(f"setpoint {cfg.setpoint_n} N is not below the limit {force_limit_n} N")
        self.cfg = cfg
        self.limit_n = force_limit_n
        self.dt_s = 1.0 / cfg.rate_hz
        self.t_ns = start_ns
        self.depth_mm = depth_mm
        self.velocity_mm_s = 0.0
        self.mouth_mm = 0.0  # the fed-forward mouth travel since the start
        self.start_rel_mm = depth_mm
        self.contact_rel_mm: float | None = None
        self.decision = Decision.SEEK
        self.reason, self.retract_to_mm = "", 0.0
        self._prev_err: float | None = None
        self._ierr = 0.0  # the error's integral (N s) for second_integral_rad_s, while regulating
        self._low_since_ns: int | None = None
        self._last_stamp_ns: int | None = None
        self._last_pred = 0.0
        self.stiffness_n_per_mm = cfg.design_stiffness_n_per_mm
        self._fit: list[tuple[float, float]] | None = []  # (seen depth, force) of the climb; None once done
        # (t_ns, relative depth) of every command, as far back as a reading can be old.
        self._history: deque[tuple[int, float]] = deque([(start_ns, depth_mm)])
        self._track: deque[tuple[int, float]] = deque()  # (t_ns, tracked mouth velocity) for the acceleration
        self._recent: deque[tuple[int, float]] = deque(maxlen=3)  # (stamp, force) of the last distinct readings

    def _rel_at(self, t_ns: int) -> float:
        """The relative depth commanded at t_ns (the last command at or before it)."""
        rel = self._history[0][1]
        for t, r in self._history:
            if t > t_ns:
                break
            rel = r
        return rel

    def _latch(self, decision: Decision, reason: str) -> None:
        self.decision = decision
        self.reason = reason
        if decision is Decision.RETRACT:
            self.retract_to_mm = self.depth_mm - self.mouth_mm - self.cfg.retract_mm
        log.info("force regulation: %s (%s)", decision.value, reason)

    def step(self, t_ns: int, reading: Reading | None, mouth_mm_s: float | None = None) -> Command:
        """One cycle at t_ns: the latest force reading (None before the first), the tracked mouth's axial
        velocity (mm/s, + away from the robot; None: no track, no feed-forward)."""
        if t_ns <= self.t_ns:
            raise ValueError(f"cycle time {t_ns} not after the last {self.t_ns}")
        dt = (t_ns - self.t_ns) * 1e-9
        self.t_ns = t_ns
        ff = self._feedforward(t_ns, mouth_mm_s)
        self._check(t_ns, reading)
        v_target = self._law(reading, ff)
        self._move(v_target, ff, dt)
        return Command(t_ns, self.depth_mm, self.velocity_mm_s, self.decision, self.reason, self._last_pred, ff)

    def _feedforward(self, t_ns: int, mouth_mm_s: float | None) -> float:
        """The tracked mouth velocity extrapolated to when this cycle's command moves the stage."""
        cfg = self.cfg
        if mouth_mm_s is None or not math.isfinite(mouth_mm_s):
            self._track.clear()  # no track: no feed-forward, and no acceleration across the gap
            return 0.0
        self._track.append((t_ns, mouth_mm_s))
        while self._track[0][0] < t_ns - round(cfg.accel_window_s * 1e9):
            self._track.popleft()
        accel = 0.0
        if len(self._track) >= 3:
            ts = [(t - t_ns) * 1e-9 for t, _ in self._track]
            tm = sum(ts) / len(ts)
            vm = sum(v for _, v in self._track) / len(ts)
            sxx = sum((t - tm) ** 2 for t in ts)
            if sxx > 0.0:
                accel = sum((t - tm) * (v - vm) for t, (_, v) in zip(ts, self._track, strict=True)) / sxx
        v = mouth_mm_s + accel * cfg.feedforward_lead_s
        return cfg.feedforward * max(-cfg.max_feedforward_mm_s, min(cfg.max_feedforward_mm_s, v))

    def _check(self, t_ns: int, reading: Reading | None) -> None:
        """The safety checks, every cycle, before the law: limit, staleness, lost contact."""
        cfg = self.cfg
        if self.decision is Decision.RETRACT:
            return
        if reading is not None and not math.isfinite(reading.force_n):
            self._latch(Decision.RETRACT, "force reading not finite")
            return
        if reading is not None and reading.force_n >= self.limit_n:
            self._latch(Decision.RETRACT, f"force {reading.force_n:.2f} N at or above the limit {self.limit_n} N")
            return
        if self.decision is Decision.LOST_CONTACT:
            return
        if reading is None or t_ns - reading.stamp_ns > cfg.max_age_s * 1e9:
            age = "none" if reading is None else f"{(t_ns - reading.stamp_ns) * 1e-9:.3f} s old"
            self._latch(Decision.RETRACT, f"force reading stale ({age})")
            return
        if self.decision is Decision.SEEK and reading.force_n >= cfg.contact_n:
            self.decision = Decision.REGULATE
            self.contact_rel_mm = self.depth_mm - self.mouth_mm
        if self.decision is Decision.REGULATE:
            if reading.force_n < cfg.lost_n:
                if self._low_since_ns is None:
                    self._low_since_ns = reading.stamp_ns
                elif reading.stamp_ns - self._low_since_ns >= cfg.lost_after_s * 1e9:
                    self._latch(Decision.LOST_CONTACT, f"force below {cfg.lost_n} N for {cfg.lost_after_s} s")
            else:
                self._low_since_ns = None

    def _law(self, reading: Reading | None, ff: float) -> float:
        """The target velocity of this cycle (before the limits)."""
        cfg = self.cfg
        if self.decision is Decision.RETRACT:
            # Back off relative to the tracked mouth, then follow it out of contact.
            return ff - cfg.retract_speed_mm_s if self.depth_mm - self.mouth_mm > self.retract_to_mm else ff
        if self.decision is Decision.LOST_CONTACT:
            return ff  # hold relative to the mouth, out of contact; the step decides what next
        assert reading is not None
        rel_now = self.depth_mm - self.mouth_mm
        seen = self._rel_at(reading.stamp_ns - round(cfg.actuator_delay_s * 1e9))
        self._fit_stiffness(reading, seen)
        k = self.stiffness_n_per_mm
        pred = reading.force_n
        if reading.force_n >= cfg.lost_n:  # the prediction holds only in contact
            pred += k * (rel_now - seen)
        self._last_pred = pred
        if pred >= self.limit_n:  # the commands already sent would cross the limit: back off now
            self._latch(Decision.RETRACT, f"predicted force {pred:.2f} N at or above the limit {self.limit_n} N")
            return self._law(reading, ff)
        rising = self._trend(reading)
        if rising >= self.limit_n:  # the wall comes at the swab faster than the law can follow
            self._latch(Decision.RETRACT, f"force rising to {rising:.2f} N within {cfg.trend_horizon_s} s")
            return self._law(reading, ff)
        if self.decision is Decision.SEEK:
            return ff + cfg.seek_speed_mm_s
        err = cfg.setpoint_n - pred
        d_err = 0.0 if self._prev_err is None else (err - self._prev_err) / self.dt_s
        self._prev_err = err
        ki = cfg.bandwidth_rad_s / k
        if (si := cfg.second_integral_rad_s) > 0.0:  # its share bounded by the speed limit (anti-windup)
            self._ierr = max(-(cap := cfg.max_speed_mm_s / (ki * si)), min(cap, self._ierr + err * self.dt_s))
        return ff + ki * (err + cfg.second_integral_rad_s * self._ierr) + cfg.proportional_s * ki * d_err

    def _trend(self, reading: Reading) -> float:
        """The newest reading plus its rise (least squares slope of the last 3, if rising) over the horizon."""
        if not self._recent or self._recent[-1][0] != reading.stamp_ns:
            self._recent.append((reading.stamp_ns, reading.force_n))
        if self.cfg.trend_horizon_s <= 0.0 or len(self._recent) < 3:
            return reading.force_n
        ts = [(t - reading.stamp_ns) * 1e-9 for t, _ in self._recent]
        tm, fm = sum(ts) / 3, sum(f for _, f in self._recent) / 3
        sxx = sum((t - tm) ** 2 for t in ts)
        slope = sum((t - tm) * (f - fm) for t, (_, f) in zip(ts, self._recent, strict=True)) / sxx if sxx else 0.0
        return reading.force_n + max(0.0, slope) * self.cfg.trend_horizon_s

    def _fit_stiffness(self, reading: Reading, seen: float) -> None:
        # Only the climb from first contact (contact_n, above the noise) counts: noise before it fits a flat wall.
        if self._fit is None or self.decision is not Decision.REGULATE or reading.stamp_ns == self._last_stamp_ns:
            return
        self._last_stamp_ns = reading.stamp_ns
        if reading.force_n < self.cfg.lost_n:
            self._fit.clear()
            return
        self._fit.append((seen, reading.force_n))
        n = len(self._fit)
        span = max(f for _, f in self._fit) - min(f for _, f in self._fit)
        if n >= self.cfg.fit_points and span >= 0.5 * (self.cfg.setpoint_n - self.cfg.contact_n):
            xm = sum(x for x, _ in self._fit) / n
            fm = sum(f for _, f in self._fit) / n
            sxx = sum((x - xm) ** 2 for x, _ in self._fit)
            if sxx > 0.0:
                slope = sum((x - xm) * (f - fm) for x, f in self._fit) / sxx
                # The upper 2-sigma bound, not the slope: too low a stiffness makes the gains too high (unstable),
                # too high only slows the loop; a climb the moving wall disturbed stays near the design value.
                resid = sum((f - fm - slope * (x - xm)) ** 2 for x, f in self._fit)
                se = math.sqrt(resid / (n - 2) / sxx)
                self.stiffness_n_per_mm = max(self.cfg.min_stiffness_n_per_mm,
                                              min(self.cfg.design_stiffness_n_per_mm, slope + 2.0 * se))
        if reading.force_n >= self.cfg.setpoint_n:
            self._fit = None  # the climb is over: the estimate stays

    def _move(self, v_target: float, ff: float, dt: float) -> None:
        cfg = self.cfg
        dv = cfg.max_accel_mm_s2 * dt
        v = max(self.velocity_mm_s - dv, min(self.velocity_mm_s + dv, v_target))
        v = max(-cfg.max_speed_mm_s, min(cfg.max_speed_mm_s, v))
        if self.decision is Decision.RETRACT:
            v = min(v, ff)  # never deeper relative to the mouth
            if self.depth_mm + v * dt - (self.mouth_mm + ff * dt) < self.retract_to_mm:
                v = (self.retract_to_mm + self.mouth_mm + ff * dt - self.depth_mm) / dt
        depth = self.depth_mm + v * dt
        self.mouth_mm += ff * dt
        rel = depth - self.mouth_mm
        if self.decision in (Decision.SEEK, Decision.REGULATE) and rel > self.start_rel_mm + cfg.max_depth_mm:
            depth = self.mouth_mm + self.start_rel_mm + cfg.max_depth_mm  # the travel limit (anti-windup)
            v = (depth - self.depth_mm) / dt
            if self.decision is Decision.SEEK:
                self._latch(Decision.LOST_CONTACT, f"no contact within {cfg.max_depth_mm} mm")
        if (self.decision is Decision.REGULATE and self.contact_rel_mm is not None
                and rel < self.contact_rel_mm - cfg.max_backoff_mm):
            self._latch(Decision.LOST_CONTACT, f"backed off {cfg.max_backoff_mm} mm from the first contact")
        self.depth_mm = depth
        self.velocity_mm_s = v
        self._history.append((self.t_ns, depth - self.mouth_mm))
        horizon = self.t_ns - round((cfg.max_age_s + cfg.actuator_delay_s + self.dt_s) * 1e9)
        while len(self._history) > 2 and self._history[1][0] <= horizon:
            self._history.popleft()
