"""The simulated stage controller's servo mode: follow a streamed setpoint with Ruckig's online (per-step) mode."""

from __future__ import annotations

import numpy as np
import ruckig

from services.station.geometry import FloatArray

AXES = 3  # x, y, z (world mm); the yaw is held while servoing
EXACT = 1e-6  # mm, mm/s, mm/s^2: a drive state this close to the target's line is on it (1 nm)


class ServoFollower:
    """Follows (target position, feed-forward velocity) along the drive axes, one Ruckig update per physics step.

    The target is what the host sent last, moved on along its velocity for at most `extrapolate_s` (the host
    sends one per control cycle; a physics step between two of them must not see a stair step), then held
    with zero velocity: a host that falls silent never drives the stage further than that, and the link
    timeout stops it soon after.

    Each step is one update of Ruckig's online interface from the drive's state (position, velocity,
    acceleration) within the per-axis speed cap and the stage's acceleration and jerk limits, never a
    hand-written profile. Two choices, both measured (docs/platform.md "Servo"):
    - Ruckig plans onto a *fixed* target state, and the time-optimal way onto a moving one passes it and
      comes back (0.56 mm spikes on a 5 mm 0.3 Hz sine). So each step plans to meet the target where it will
      be `lookahead_s` later, in at least that time (`minimum_duration`): an intercept, exact on a ramp, no
      overshoot on a step, and a correction spread over `lookahead_s` instead of taken as fast as the
      limits allow (a stage reversing onto every force correction swings the force on a stiff wall).
    - One single-axis Ruckig per drive axis: three axes in one Ruckig are time-synchronised, which stretches
      the axial motion to the duration of a lateral one (0.41 mm of axial error during a 3 mm lateral step);
      the drives are independent, so are their profiles.
    The state is continuous across target changes, so a stop planned from it (plan_stop) starts from where
    the drive really is.
    """

    def __init__(self, pos: FloatArray, accel_mm_s2: float, jerk_mm_s3: float, extrapolate_s: float,
                 lookahead_s: float) -> None:
        self.pos = np.asarray(pos, dtype=np.float64).copy()
        self.vel = np.zeros(AXES)
        self.acc = np.zeros(AXES)
        self.extrapolate_s = extrapolate_s
        self.lookahead_s = lookahead_s
        self._otg = [ruckig.Ruckig(1, 0.01) for _ in range(AXES)]
        self._inp = [ruckig.InputParameter(1) for _ in range(AXES)]
        self._out = [ruckig.OutputParameter(1) for _ in range(AXES)]
        for inp in self._inp:
            inp.max_acceleration = [accel_mm_s2]
            inp.max_jerk = [jerk_mm_s3]
            inp.target_acceleration = [0.0]
            inp.minimum_duration = lookahead_s
        self.target = self.pos.copy()
        self.target_vel = np.zeros(AXES)
        self.speed_mm_s = 1.0
        self._age_s = 0.0
        self.updates = 0  # setpoints received
        self.failures = 0  # steps without a profile (not expected)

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
        meet = self.target + self.target_vel * (min(self._age_s, self.extrapolate_s) + self.lookahead_s)
        ff = self.target_vel if moving_on else np.zeros(AXES)
        self._age_s += dt
        for i in range(AXES):
            if abs(self.acc[i]) < EXACT and abs(self.vel[i] - ff[i]) < EXACT \
                    and abs(self.pos[i] + self.vel[i] * self.lookahead_s - meet[i]) < EXACT:
                # Already on the target's line: Ruckig's profile is that line, but with the target reachable in
                # exactly minimum_duration at zero acceleration, rounding can make it pick a profile that
                # bumps (seen: 13 um and 0.7 mm/s on a steady 7 mm/s ramp, from a state 1e-9 off). Move on along
                # the line.
                self.pos[i] += self.vel[i] * dt
                self.acc[i] = 0.0
                continue
            inp, otg, out = self._inp[i], self._otg[i], self._out[i]
            inp.current_position = [float(self.pos[i])]
            inp.current_velocity = [float(self.vel[i])]
            inp.current_acceleration = [float(self.acc[i])]
            inp.target_position = [float(meet[i])]
            inp.target_velocity = [float(ff[i])]
            inp.max_velocity = [self.speed_mm_s]
            otg.delta_time = dt
            try:
                res = otg.update(inp, out)
            except ruckig.RuckigError:
                res = None
            if res not in (ruckig.Result.Working, ruckig.Result.Finished):
                # No profile (not expected: the inputs are within the limits): hold this axis rather than jump.
                self.failures += 1
                self.vel[i] = self.acc[i] = 0.0
                continue
            self.pos[i] = out.new_position[0]
            self.vel[i] = out.new_velocity[0]
            self.acc[i] = out.new_acceleration[0]
