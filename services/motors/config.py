"""Configuration of the motors service (`configs/motors.toml`), checked against the kinematic model."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec
import numpy as np

from services.common.bus import BusConfig
from services.common.config import ConfigError, load_toml, resolve
from services.robot_model import model as kin
from services.robot_model.robot import N_CABLES, RobotModel, load_model

PosMm = Annotated[float, msgspec.Meta(ge=0.0, le=2_000.0)]
PosFloat = Annotated[float, msgspec.Meta(gt=0.0, le=1e6)]
SmallPos = Annotated[float, msgspec.Meta(gt=0.0, le=100.0)]
Motor = Annotated[int, msgspec.Meta(ge=0, le=N_CABLES - 1)]
MotorName = Annotated[str, msgspec.Meta(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_.\-]+$")]


class MotorConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """One cable drive: spool geometry, direction, home length, soft limits and dynamic limits."""

    name: MotorName
    cable: MotorName
    spool_radius_mm: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)]
    steps_per_rev: Annotated[int, msgspec.Meta(ge=1, le=100_000)]
    microsteps: Annotated[int, msgspec.Meta(ge=1, le=256)]
    # +1: a positive step pays out cable (the cable gets longer); -1: it winds cable in.
    direction: Literal[1, -1]
    home_mm: PosMm
    min_mm: PosMm
    max_mm: PosMm
    max_velocity_mm_s: Annotated[float, msgspec.Meta(gt=0.0, le=1_000.0)]
    max_accel_mm_s2: Annotated[float, msgspec.Meta(gt=0.0, le=100_000.0)]
    max_jerk_mm_s3: Annotated[float, msgspec.Meta(gt=0.0, le=1e7)] = 10_000.0


class FaultSpec(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A fault the sim backend injects `after_s` seconds of commanded motion (tests and demos)."""

    kind: Literal["stall", "step_loss", "driver_fault"]
    motor: Motor
    after_s: Annotated[float, msgspec.Meta(ge=0.0, le=3600.0)] = 0.0
    steps: Annotated[int, msgspec.Meta(ge=1, le=1_000_000)] = 50


class SimBackendConfig(msgspec.Struct, tag="sim", tag_field="type", forbid_unknown_fields=True, kw_only=True):
    # Power-on position of each motor relative to its home switch, in steps (homing finds the switch).
    start_offset_steps: Annotated[list[int], msgspec.Meta(min_length=8, max_length=8)] = msgspec.field(
        default_factory=lambda: [0] * N_CABLES
    )
    homing_speed_mm_s: SmallPos = 10.0
    faults: list[FaultSpec] = msgspec.field(default_factory=list)


class SerialBackendConfig(
    msgspec.Struct, tag="serial", tag_field="type", forbid_unknown_fields=True, kw_only=True
):
    port: Annotated[str, msgspec.Meta(min_length=1, max_length=256)]
    baud: Annotated[int, msgspec.Meta(ge=1200, le=12_000_000)] = 921_600
    # One exchange (command line out, reply line in) must finish within this.
    reply_timeout_s: Annotated[float, msgspec.Meta(gt=0.0, le=5.0)] = 0.05
    # Consecutive failed exchanges (no reply, or only garbage) before the backend reports a fault.
    max_failures: Annotated[int, msgspec.Meta(ge=1, le=100)] = 3
    # The controller stops on its own when no valid command arrives for this long.
    controller_watchdog_ms: Annotated[int, msgspec.Meta(ge=5, le=10_000)] = 200
    reconnect_interval_s: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 0.5


BackendConfig = SimBackendConfig | SerialBackendConfig


class MotorsParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    robot: str = "configs/robot.toml"
    clock: Literal["wall", "sim"] = "wall"
    rate_hz: Annotated[float, msgspec.Meta(ge=1.0, le=2_000.0)] = 100.0
    # motors/state at rest (nothing moving, homing or changing): a keepalive at this rate instead of one
    # state per control cycle (services/common/cadence.py); the control loop itself keeps `rate_hz`.
    idle_state_hz: Annotated[float, msgspec.Meta(ge=1.0, le=2_000.0)] = 10.0
    # Margin added on both sides of the kinematic cable range to make the soft limits (checked at load).
    limit_margin_mm: Annotated[float, msgspec.Meta(ge=0.0, le=50.0)] = 2.0
    max_following_error_mm: SmallPos = 0.5
    # A trajectory's first setpoint at t_s = 0 must be this close to where the motors are.
    trajectory_start_tol_mm: SmallPos = 0.1
    # Relative slack on velocity/acceleration checks of trajectories (sampling noise of the planner).
    trajectory_limit_slack: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.02
    # The deadman: a moving (or homing) motor set stops, with a controlled deceleration, when its
    # commanding client's heartbeat on <prefix>/safety/heartbeat is older than this (or its token is gone).
    deadman_s: Annotated[float, msgspec.Meta(ge=0.01, le=10.0)] = 0.1
    require_homing: bool = True
    motors: Annotated[list[MotorConfig], msgspec.Meta(min_length=N_CABLES, max_length=N_CABLES)]


class MotorsConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    bus: BusConfig = msgspec.field(default_factory=BusConfig)
    motors: MotorsParams
    backend: BackendConfig = msgspec.field(default_factory=SimBackendConfig)


@dataclass(frozen=True)
class Axis:
    """One motor's numbers in steps: the unit every computation of the service uses."""

    name: str
    cable: str
    mm_per_step: float
    direction: int
    home_mm: float
    min_steps: int
    max_steps: int
    vmax: float  # steps/s
    amax: float  # steps/s^2
    jmax: float  # steps/s^3

    @classmethod
    def from_config(cls, m: MotorConfig) -> Axis:
        mps = 2.0 * math.pi * m.spool_radius_mm / (m.steps_per_rev * m.microsteps)
        a = (m.min_mm - m.home_mm) / (m.direction * mps)
        b = (m.max_mm - m.home_mm) / (m.direction * mps)
        lo, hi = min(a, b), max(a, b)
        return cls(
            name=m.name, cable=m.cable, mm_per_step=mps, direction=m.direction, home_mm=m.home_mm,
            # Inward rounding: a whole-step limit never lies outside the millimetre limit.
            min_steps=math.ceil(lo - 1e-9), max_steps=math.floor(hi + 1e-9),
            vmax=m.max_velocity_mm_s / mps, amax=m.max_accel_mm_s2 / mps, jmax=m.max_jerk_mm_s3 / mps,
        )

    def steps_of(self, mm: float) -> float:
        return (mm - self.home_mm) / (self.direction * self.mm_per_step)

    def mm_of(self, steps: float) -> float:
        return self.home_mm + self.direction * steps * self.mm_per_step


def axes(cfg: MotorsParams) -> list[Axis]:
    return [Axis.from_config(m) for m in cfg.motors]


def cable_ranges(model: RobotModel, samples: int = 4001) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of every cable length over the whole joint box.

    A section's share of a cable's length depends only on that section's angle, so the extremes over the
    box are sums of per-section extremes, each found on a fine 1-D sweep (plus both limits and 0).
    """
    zero = np.zeros(len(model.limit))
    base = kin.cable_lengths(model, zero)
    share0 = kin.cable_contributions(model, zero)
    lo = np.zeros(N_CABLES)
    hi = np.zeros(N_CABLES)
    for j in range(len(model.limit)):
        sweep = np.unique(np.concatenate([np.linspace(-model.limit[j], model.limit[j], samples), [0.0]]))
        alpha = np.zeros((sweep.size, len(model.limit)))
        alpha[:, j] = sweep
        # Only section j bends, so the change of every length is the change of section j's share.
        shares = kin.cable_lengths_batch(model, alpha) - base + share0[:, j]
        lo += shares.min(axis=0)
        hi += shares.max(axis=0)
    return lo, hi


def check_against_model(cfg: MotorsParams, model: RobotModel) -> None:
    """The motors must match the robot: cable names, home lengths at alpha = 0, limits covering the range.

    Soft limits must contain the kinematic range and stay within it plus `limit_margin_mm` (+0.01 mm
    for the rounding of the written numbers), so a changed robot.toml cannot leave stale limits behind.
    """
    names = [m.cable for m in cfg.motors]
    if names != list(model.cable_names):
        raise ConfigError(f"motors drive cables {names}, the robot has {list(model.cable_names)} (same order)")
    if len({m.name for m in cfg.motors}) != N_CABLES:
        raise ConfigError("motor names must be unique")
    home = kin.cable_lengths(model, np.zeros(len(model.limit)))
    lo, hi = cable_ranges(model)
    margin = cfg.limit_margin_mm
    for i, m in enumerate(cfg.motors):
        if abs(m.home_mm - home[i]) > 1e-3:
            raise ConfigError(f"motor {m.name}: home_mm {m.home_mm} != cable {m.cable} at alpha=0 ({home[i]:.4f})")
        want_lo, want_hi = lo[i] - margin, hi[i] + margin
        if not (want_lo - 0.01 <= m.min_mm <= lo[i] and hi[i] <= m.max_mm <= want_hi + 0.01):
            raise ConfigError(
                f"motor {m.name}: soft limits [{m.min_mm}, {m.max_mm}] mm do not match the kinematic range of "
                f"cable {m.cable} [{lo[i]:.3f}, {hi[i]:.3f}] mm plus a {margin} mm margin: expected "
                f"[{want_lo:.2f}, {want_hi:.2f}]"
            )


def load_config(path: str) -> MotorsConfig:
    cfg = load_toml(path, MotorsConfig)
    if cfg.motors.idle_state_hz > cfg.motors.rate_hz:
        raise ConfigError(f"config {path}: [motors].idle_state_hz {cfg.motors.idle_state_hz} is above rate_hz "
                          f"{cfg.motors.rate_hz} (at most one state per control cycle)")
    try:
        model = load_model(resolve(path, cfg.motors.robot))
    except ValueError as exc:
        raise ConfigError(f"config {path}: [motors].robot: {exc}") from exc
    try:
        check_against_model(cfg.motors, model)
    except ConfigError as exc:
        raise ConfigError(f"config {path}: {exc}") from exc
    return cfg
