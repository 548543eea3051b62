"""Turns move/trajectory commands into checked motions in whole steps (limits, rounding, feasibility)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.common.bus import RequestFailed
from services.interfaces.motors import MAX_MOTION_S, DoneReason, MotorCommand, Move, Profile, Trajectory

from . import profile as prof
from .config import Axis, MotorsParams

# Times at which a new motion is sampled before it is accepted (plus both ends): a cheap proof that it
# gives finite setpoints inside the limits, so no accepted command can fail later in the control loop.
SANITY_SAMPLES = 16


class Replan(Exception):
    """The motors moved between planning and acceptance: the command must be planned again from here."""


@dataclass
class Motion:
    """An active motion: `sample(t)` gives float steps at motion time t (one period per cycle)."""

    kind: str
    cmd_id: str
    client: str | None
    sample: Callable[[float], np.ndarray]
    duration: float
    target_steps: list[int]
    reason: DoneReason = DoneReason.COMPLETED  # what the done event will say
    detail: str = ""
    t: float = 0.0
    sent_final: bool = False


@dataclass
class Prepared:
    """A command checked against everything but the live state, from the position it was planned from."""

    cmd: MotorCommand
    start: tuple[int, ...] | None = None
    motion: Motion | None = None
    rounding_mm: list[float] = field(default_factory=list)


class Planner:
    """Stateless: every method depends only on the config and the start position it is given."""

    def __init__(self, params: MotorsParams, axes: list[Axis]) -> None:
        self.p = params
        self.axes = axes
        self.names = [a.name for a in axes]
        self.vmax = np.array([a.vmax for a in axes])
        self.amax = np.array([a.amax for a in axes])
        self.jmax = np.array([a.jmax for a in axes])
        self.mps = np.array([a.mm_per_step for a in axes])
        self.lo = np.array([a.min_steps for a in axes])
        self.hi = np.array([a.max_steps for a in axes])
        self.min_mm = np.array([m.min_mm for m in params.motors])
        self.max_mm = np.array([m.max_mm for m in params.motors])
        self.home_mm = np.array([a.home_mm for a in axes])
        self.sign = np.array([a.direction * a.mm_per_step for a in axes])

    def rounded(self, mm: list[float]) -> tuple[list[int], list[float]]:
        """Whole steps for cable lengths, and the rounding (requested minus applied, mm)."""
        steps, rounding = [], []
        for ax, v in zip(self.axes, mm, strict=True):
            s = min(max(round(ax.steps_of(v)), ax.min_steps), ax.max_steps)
            steps.append(s)
            rounding.append(v - ax.mm_of(s))
        return steps, rounding

    def check_limits(self, mm: list[float], what: str) -> None:
        for m, v in zip(self.p.motors, mm, strict=True):
            if not m.min_mm <= v <= m.max_mm:
                raise RequestFailed(
                    "limit", f"{what}: cable {m.cable} ({m.name}) {v:.3f} mm is outside its soft limits "
                    f"[{m.min_mm}, {m.max_mm}] mm",
                )

    def prepare(self, cmd: MotorCommand, start: tuple[int, ...]) -> Prepared:
        """Limits, profile and setpoint feasibility from `start`; raises RequestFailed naming the problem.

        Arithmetic trouble (overflow, division by zero, a non-finite value) is a rejection too, never an
        exception that escapes: the bounds on the message types should make it unreachable, this is the
        last resort.
        """
        try:
            with np.errstate(over="raise", divide="raise", invalid="raise"):
                if isinstance(cmd, Move):
                    prep = self._move(cmd, start)
                elif isinstance(cmd, Trajectory):
                    prep = self._trajectory(cmd, start)
                else:
                    return Prepared(cmd)
                assert prep.motion is not None
                self._check_motion(prep.motion)
                return prep
        except (ArithmeticError, ValueError, FloatingPointError) as exc:
            raise RequestFailed("bad_request", f"{cmd.id}: cannot be planned ({type(exc).__name__}: {exc})") from exc

    def _check_motion(self, m: Motion) -> None:
        if not (np.isfinite(m.duration) and 0.0 <= m.duration <= MAX_MOTION_S):
            raise RequestFailed("bad_request", f"the {m.kind} would take {m.duration:.4g} s, longer than the "
                                f"{MAX_MOTION_S:.0f} s limit (raise speed_mm_s or shorten duration_s)")
        for t in np.append(np.linspace(0.0, m.duration, SANITY_SAMPLES), m.duration + 1.0):
            x = np.asarray(m.sample(float(t)), dtype=np.float64)
            if not np.isfinite(x).all() or (x < self.lo - 1.0).any() or (x > self.hi + 1.0).any():
                raise RequestFailed("bad_request", f"the {m.kind} leaves the limits at t={t:.3f} s (planner bug?)")

    def _move(self, cmd: Move, start: tuple[int, ...]) -> Prepared:
        if cmd.duration_s is not None and cmd.speed_mm_s is not None:
            raise RequestFailed("bad_request", "give at most one of duration_s and speed_mm_s")
        self.check_limits(cmd.target_mm, "target")
        target, rounding = self.rounded(cmd.target_mm)
        vmax = self.vmax if cmd.speed_mm_s is None else np.minimum(self.vmax, cmd.speed_mm_s / self.mps)
        try:
            pr = prof.plan_sync(start, target, vmax, self.amax, self.jmax, cmd.profile is Profile.SCURVE,
                                cmd.duration_s, self.names)
        except prof.ProfileError as exc:
            raise RequestFailed("too_fast", str(exc)) from exc
        motion = Motion("move", cmd.id, cmd.client, pr.at, pr.T, target)
        return Prepared(cmd, start, motion, rounding)

    def _trajectory(self, cmd: Trajectory, start: tuple[int, ...]) -> Prepared:
        # Vectorised: a maximal trajectory is prepared in a few milliseconds.
        pts = cmd.points
        t = np.fromiter((sp.t_s for sp in pts), dtype=np.float64, count=len(pts))
        cab = np.array([sp.cable_mm for sp in pts], dtype=np.float64)
        out = (cab < self.min_mm) | (cab > self.max_mm)
        if out.any():
            k, i = (int(v) for v in np.argwhere(out)[0])
            self.check_limits(pts[k].cable_mm, f"setpoint {k} (t_s={pts[k].t_s})")
            raise AssertionError("unreachable")  # check_limits raised for setpoint k
        x = (cab - self.home_mm) / self.sign
        here = np.array(start, dtype=np.float64)
        if t[0] <= 0.0:
            jump_mm = np.abs(x[0] - here) * self.mps
            if jump_mm.max() > self.p.trajectory_start_tol_mm:
                i = int(np.argmax(jump_mm))
                raise RequestFailed(
                    "too_fast", f"setpoint 0 at t_s=0: cable {self.axes[i].cable} would jump {jump_mm[i]:.3f} mm "
                    f"from where it is (tolerance {self.p.trajectory_start_tol_mm} mm)",
                )
            x[0] = here  # start exactly where the motors are
        else:
            t = np.concatenate([[0.0], t])
            x = np.vstack([here, x])
        try:
            prof.check_track(t, x, self.vmax, self.amax, self.p.trajectory_limit_slack, self.names, self.mps)
        except prof.ProfileError as exc:
            raise RequestFailed("too_fast", str(exc)) from exc
        target, rounding = self.rounded(pts[-1].cable_mm)
        x[-1] = target
        track = prof.Track(t, x)
        motion = Motion("trajectory", cmd.id, cmd.client, track.sample, track.T, target)
        return Prepared(cmd, start, motion, rounding)

    def decel(self, m: Motion, setpoint: list[int], period: float, reason: DoneReason, detail: str) -> Motion:
        """A synchronised ramp to rest (Ruckig, within every motor's acceleration and jerk limit) from the
        current setpoint, with the velocity and acceleration of motion `m` over its last two periods (from its
        unrounded samples: the rounded setpoints would make them noisy by a step per period), replacing `m`."""
        here = np.array(setpoint, dtype=np.float64)
        x0, x1, x2 = (np.asarray(m.sample(max(m.t - k * period, 0.0)), dtype=np.float64) for k in (0, 1, 2))
        v0 = (x0 - x1) / period
        a0 = (x0 - 2.0 * x1 + x2) / (period * period)
        ramp = prof.Decel.plan(here, v0, self.amax, self.jmax, a0)
        end = [int(v) for v in np.clip(np.round(ramp.target), self.lo, self.hi)]
        return Motion(m.kind, m.cmd_id, m.client, lambda t: ramp.sample(t)[0], ramp.T, end,
                      reason=reason, detail=detail)
