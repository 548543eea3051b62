"""The tool head's axial load cell as the simulator models it: bandwidth, sample rate and a seeded bias with drift.

The tool head's `sim` sensor backend reads its output (`ToolTruth.sensor_force_n`) and adds its own white noise;
the true force stays in `ToolTruth.force_n` for evaluation.
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np


class LoadCellParams(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[sim.force_sensor]`. Off: no sensor output in the truth (the tool head reads the true force)."""

    enabled: bool = False
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**31)] = 0
    bias_n: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.03  # the zero offset, drawn in [-bias_n, bias_n]
    drift_n: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.01  # a slow (thermal) drift's amplitude
    drift_period_s: Annotated[float, msgspec.Meta(ge=10.0, le=86_400.0)] = 600.0
    rate_hz: Annotated[float, msgspec.Meta(ge=1.0, le=2_000.0)] = 100.0  # the board samples this often
    bandwidth_hz: Annotated[float, msgspec.Meta(ge=0.5, le=1_000.0)] = 30.0  # first-order, the cell + its filter


class LoadCell:
    """Stepped with the physics: a first-order low-pass of the true axial force, sampled and held at rate_hz,
    plus bias(t). A pure function of the force history and the step times (the same floats on replay)."""

    def __init__(self, p: LoadCellParams) -> None:
        self.p = p
        rng = np.random.default_rng([p.seed, 2])
        self.bias0 = float(rng.uniform(-p.bias_n, p.bias_n))
        self.drift_phase = float(rng.uniform(0.0, 2.0 * math.pi))
        self.period_s = 1.0 / p.rate_hz
        self.filtered = 0.0
        self.reading = self.bias(0.0)  # the held sample: what the board outputs now
        self.next_sample_s = 0.0
        self.samples = 0

    def bias(self, t_s: float) -> float:
        return self.bias0 + self.p.drift_n * math.sin(2.0 * math.pi * t_s / self.p.drift_period_s + self.drift_phase)

    def step(self, t_s: float, dt: float, force_n: float) -> None:
        """The true force `force_n` over the step that ended at t_s (dt long)."""
        if dt > 0.0:
            # Exact for a force held over the step: the filter's state after dt.
            self.filtered += (force_n - self.filtered) * (1.0 - math.exp(-dt * 2.0 * math.pi * self.p.bandwidth_hz))
        if t_s + 1e-12 >= self.next_sample_s:
            self.reading = self.filtered + self.bias(t_s)
            self.samples += 1
            # The board's own clock: samples on its grid, none made up for a step longer than a period.
            self.next_sample_s = (math.floor(t_s / self.period_s + 1e-9) + 1) * self.period_s
