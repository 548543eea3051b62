"""The motor backend interface, the limit guard every backend shares, and the registry keyed by `type`."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from services.common.registry import pick, type_tag
from services.motors.config import Axis, BackendConfig, SerialBackendConfig, SimBackendConfig


class BackendError(RuntimeError):
    """The backend cannot talk to its hardware at all (start-up); runtime problems are `fault` states."""


@dataclass
class BackendState:
    """What the drives report, at the start of the segment just commanded (or now, if none was).

    `velocity_steps_s` is the velocity of the segment now being executed (zero when stopped).
    """

    position_steps: list[int]
    velocity_steps_s: list[float]
    enabled: bool
    homing: bool
    homed: bool
    fault: str | None = None
    info: dict[str, int] = field(default_factory=dict)


class MotorBackend(ABC):
    """Eight motors that move to a whole-step target in each control cycle.

    `send_command` is the only way to move: it clamps the targets to the soft limits and to what each
    motor can travel in the segment (its velocity limit), sends what remains and returns it; the service
    reports that applied command, never the request (LeRobot's `send_action` contract). Every method is
    called from the control thread only.
    """

    def __init__(self, axes: list[Axis]) -> None:
        self.axes = axes
        self._last: list[int] | None = None  # the last applied target, None after any re-sync
        # (segment duration, each axis's steps-per-segment bound, its soft limits): the duration is the
        # control period in every cycle, so the bounds are computed once, not per axis per cycle.
        self._bounds: tuple[float, list[tuple[int, int, int]]] | None = None
        self.clamped = 0  # commands that had to be clamped: a planning bug upstream if ever non-zero

    # --- life cycle -------------------------------------------------------------------------------
    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def disconnect(self) -> None: ...

    # --- state and commands -----------------------------------------------------------------------
    @abstractmethod
    def read_state(self) -> BackendState: ...

    @abstractmethod
    def _send(self, target_steps: list[int], duration_s: float) -> None: ...

    @abstractmethod
    def enable(self) -> None: ...

    @abstractmethod
    def disable(self) -> None: ...

    @abstractmethod
    def home(self) -> None:
        """Start the homing routine; `read_state().homing` is true until it ends."""

    @abstractmethod
    def halt(self) -> None:
        """Stop every motor now (aborting homing) and hold; not latched in the drives."""

    @abstractmethod
    def estop(self) -> None:
        """Stop every motor now, without a ramp, and hold; the drives latch it until `clear_fault`."""

    @abstractmethod
    def clear_fault(self) -> None: ...

    def resync(self) -> None:
        """Forget the last target: the next command's step guard starts from the reported position."""
        self._last = None

    def send_command(self, target_steps: Sequence[int], duration_s: float, position: Sequence[int]) -> list[int]:
        """Clamp to limits and per-segment travel, send, and return the applied targets."""
        ref = self._last if self._last is not None else list(position)
        if self._bounds is None or self._bounds[0] != duration_s:
            self._bounds = (duration_s, [(math.ceil(ax.vmax * duration_s * 1.05) + 1, ax.min_steps, ax.max_steps)
                                         for ax in self.axes])
        bounds = self._bounds[1]
        applied: list[int] = []
        clamped = False
        for (reach, lo, hi), want, last in zip(bounds, target_steps, ref, strict=True):
            w = int(want)
            t = min(max(w, lo, last - reach), hi, last + reach)
            clamped = clamped or t != w
            applied.append(t)
        if clamped:
            self.clamped += 1
        self._send(applied, duration_s)
        self._last = applied
        return applied


def _make_sim(cfg: BackendConfig, axes: list[Axis]) -> MotorBackend:
    from .sim import SimBackend

    assert isinstance(cfg, SimBackendConfig)
    return SimBackend(cfg, axes)


def _make_serial(cfg: BackendConfig, axes: list[Axis]) -> MotorBackend:
    from .serial import SerialBackend

    assert isinstance(cfg, SerialBackendConfig)
    return SerialBackend(cfg, axes)


# The explicit registry: the config's `[backend].type` string -> factory (imports only the one chosen).
REGISTRY: dict[str, Callable[[BackendConfig, list[Axis]], MotorBackend]] = {
    "sim": _make_sim,
    "serial": _make_serial,
}


def backend_type(cfg: BackendConfig) -> str:
    return type_tag(cfg)


def create_backend(cfg: BackendConfig, axes: list[Axis]) -> MotorBackend:
    return pick(REGISTRY, cfg, "motor backend", BackendError)(cfg, axes)
