"""Simulated motors: ideal steppers that follow every segment, with stall, step-loss and driver-fault injection."""

from __future__ import annotations

import logging
import math
import time

from services.motors.config import Axis, FaultSpec, SimBackendConfig

from . import BackendState, MotorBackend

log = logging.getLogger(__name__)


class SimBackend(MotorBackend):
    """Ideal motors: each segment's target is reached exactly by the next command.

    The reported position is the drive's step counter; `true` is the position relative to the home
    switch (counter + power-on offset), which homing zeroes. Injected faults fire after `after_s` seconds
    of commanded motion: `stall` (the motor stops following), `step_loss` (it falls `steps` behind, for
    good), `driver_fault` (the drive reports a fault and stops).
    """

    def __init__(self, cfg: SimBackendConfig, axes: list[Axis]) -> None:
        super().__init__(axes)
        self.cfg = cfg
        n = len(axes)
        self.pos = [0] * n  # step counter at the start of the current segment
        self.pending = [0] * n  # where the current segment ends
        self.vel = [0.0] * n
        self.offset = list(cfg.start_offset_steps)  # true = counter + offset
        self.enabled = False
        self.homing = False
        self.homed = False
        self.fault: str | None = None
        self.stalled = [False] * n
        self.lost = [0] * n
        self.motion_s = 0.0
        self._pending_faults: list[FaultSpec] = sorted(cfg.faults, key=lambda f: f.after_s)
        self._last_read = time.monotonic()
        self.connected = False

    def connect(self) -> None:
        self.connected = True
        log.info("sim motors connected (%d motors, offsets %s)", len(self.axes), self.offset)

    def disconnect(self) -> None:
        self.connected = False

    # --- fault injection --------------------------------------------------------------------------
    def inject(self, kind: str, motor: int, steps: int = 50) -> None:
        name = self.axes[motor].name
        if kind == "stall":
            self.stalled[motor] = True
            log.warning("sim: %s stalls", name)
        elif kind == "step_loss":
            self.lost[motor] += steps
            self.pos[motor] -= steps * (1 if self.vel[motor] >= 0 else -1)
            self.pending[motor] = self.pos[motor]
            log.warning("sim: %s loses %d steps", name, steps)
        elif kind == "driver_fault":
            self.fault = f"driver fault on {name} (overcurrent)"
            self.stalled[motor] = True
            log.warning("sim: %s", self.fault)
        else:
            raise ValueError(f"unknown fault kind {kind!r}")

    def _fire_due_faults(self) -> None:
        while self._pending_faults and self.motion_s >= self._pending_faults[0].after_s:
            f = self._pending_faults.pop(0)
            self.inject(f.kind, f.motor, f.steps)

    # --- interface --------------------------------------------------------------------------------
    def _complete_segment(self) -> None:
        for i in range(len(self.pos)):
            if not self.stalled[i]:
                self.pos[i] = self.pending[i]
        self.pending = list(self.pos)

    def _send(self, target_steps: list[int], duration_s: float) -> None:
        self._complete_segment()
        if not self.enabled or self.homing:
            self.vel = [0.0] * len(self.pos)
            return
        moving = any(t != p for t, p in zip(target_steps, self.pos, strict=True))
        if moving:
            self.motion_s += duration_s
            self._fire_due_faults()
        for i, t in enumerate(target_steps):
            if self.stalled[i]:
                self.vel[i] = 0.0
                continue
            self.pending[i] = t
            self.vel[i] = (t - self.pos[i]) / duration_s

    def _advance_homing(self) -> None:
        now = time.monotonic()
        dt, self._last_read = now - self._last_read, now
        if not self.homing:
            return
        done = True
        for i, ax in enumerate(self.axes):
            true = self.pos[i] + self.offset[i]
            step = max(1, math.floor(self.cfg.homing_speed_mm_s / ax.mm_per_step * dt))
            move = max(-step, min(step, -true))
            self.pos[i] += move
            self.vel[i] = move / dt if dt > 0 else 0.0
            done = done and self.pos[i] + self.offset[i] == 0
        if done:
            self.pos = [0] * len(self.pos)
            self.offset = [0] * len(self.pos)
            self.pending = list(self.pos)
            self.vel = [0.0] * len(self.pos)
            self.homing, self.homed = False, True
            log.info("sim: homed")

    def read_state(self) -> BackendState:
        self._advance_homing()
        return BackendState(
            position_steps=list(self.pos), velocity_steps_s=list(self.vel), enabled=self.enabled,
            homing=self.homing, homed=self.homed, fault=self.fault,
        )

    def _halt(self) -> None:
        self.pending = list(self.pos)
        self.vel = [0.0] * len(self.pos)
        self.resync()

    def enable(self) -> None:
        self._complete_segment()
        self.enabled = True
        self._halt()

    def disable(self) -> None:
        self._complete_segment()
        self.enabled = False
        self.homing = False
        self._halt()

    def home(self) -> None:
        self._complete_segment()
        self._halt()
        self.homing = True
        self.homed = False
        self._last_read = time.monotonic()

    def halt(self) -> None:
        self.estop()

    def estop(self) -> None:
        # The segment commanded last cycle has just ended (ideal motors); nothing moves from now on.
        self._complete_segment()
        self.homing = False
        self._halt()

    def clear_fault(self) -> None:
        self.fault = None
        self.stalled = [False] * len(self.pos)
        self._halt()
