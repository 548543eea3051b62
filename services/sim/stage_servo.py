"""The simulated stage controller's servo mode: follow a streamed setpoint with Ruckig's online (per-step) mode."""

from __future__ import annotations

import numpy as np
import ruckig

from services.station.geometry import FloatArray

AXES = 3  # x, y, z (world mm); the yaw is held while servoing


class ServoFollower:
    """Follows (target position, feed-forward velocity) along the drive axes, one Ruckig update per physics step.

    The target is what the host sent last, moved on along its velocity for at most `extrapolate_s` (the host
    sends one per control cycle; a physics step between two of them must not see a stair step), then held
    with zero velocity: a host that falls silent never drives the stage further than that, and the link
    timeout stops it soon after. Each step is a time-optimal, jerk-limited move from the current state
    (position, velocity, acceleration) toward the target within the per-axis speed cap and the stage's
    acceleration and jerk limits (services/sim/stage_motion.py's limits): Ruckig's online interface, never
    a hand-written profile. The state is continuous across target changes, so a stop planned from it
    (plan_stop) starts from where the drive really is.
    """

    def __init__(self, pos: FloatArray, accel_mm_s2: float, jerk_mm_s3: float, extrapolate_s: float,
                 lookahead_s: float) -> None:
        self.pos = np.asarray(pos, dtype=np.float64).copy()
        self.vel = np.zeros(AXES)
        self.acc = np.zeros(AXES)
        self.extrapolate_s = extrapolate_s
        self.lookahead_s = lookahead_s
        self._otg = ruckig.Ruckig(AXES, 0.01)
        self._inp = ruckig.InputParameter(AXES)
        self._out = ruckig.OutputParameter(AXES)
        self._inp.max_acceleration = [accel_mm_s2] * AXES
        self._inp.max_jerk = [jerk_mm_s3] * AXES
        self._inp.target_acceleration = [0.0] * AXES
        self.target = self.pos.copy()
        self.target_vel = np.zeros(AXES)
        self.speed_mm_s = 1.0
        self._age_s = 0.0
        self.updates = 0  # setpoints received

    def set_target(self, target: FloatArray, velocity: FloatArray, speed_mm_s: float) -> None:
        """A new setpoint (world axes): from now on, the stage follows it."""
        self.target = np.asarray(target, dtype=np.float64).copy()
        # Ruckig needs the target velocity within the velocity limit: the cap is per axis (the drives').
        self.target_vel = np.clip(np.asarray(velocity, dtype=np.float64), -speed_mm_s, speed_mm_s)
        self.speed_mm_s = speed_mm_s
        self._age_s = 0.0
        self.updates += 1

    def step(self, dt: float) -> None:
        """Advance the drive state by dt seconds toward the (extrapolated) setpoint."""
        if dt <= 0.0:
            return
        # The target as of this step's start (its age then), met lookahead_s later (Ruckig counts from now).
        moving_on = self._age_s < self.extrapolate_s
        ahead = min(self._age_s, self.extrapolate_s) + self.lookahead_s
        self._age_s += dt
        inp = self._inp
        inp.current_position = self.pos.tolist()
        inp.current_velocity = self.vel.tolist()
        inp.current_acceleration = self.acc.tolist()
        inp.target_position = (self.target + self.target_vel * ahead).tolist()
        inp.target_velocity = (self.target_vel if moving_on else np.zeros(AXES)).tolist()
        inp.max_velocity = [self.speed_mm_s] * AXES
        inp.minimum_duration = self.lookahead_s
        self._otg.delta_time = dt
        try:
            res = self._otg.update(inp, self._out)
        except ruckig.RuckigError:
            res = None
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            # No profile (not expected: the inputs are clamped to the limits): hold still rather than jump.
            self.vel = np.zeros(AXES)
            self.acc = np.zeros(AXES)
            return
        out = self._out
        self.pos = np.asarray(out.new_position, dtype=np.float64)
        self.vel = np.asarray(out.new_velocity, dtype=np.float64)
        self.acc = np.asarray(out.new_acceleration, dtype=np.float64)
