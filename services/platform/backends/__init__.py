"""The stage backend interface and the registry keyed by the config's `type`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from services.common.keys import Keys
from services.common.registry import pick, type_tag
from services.platform.config import BackendConfig, SerialBackendConfig, SimBackendConfig


class BackendError(RuntimeError):
    """The backend cannot be built at all (start-up); runtime problems are `fault` readings."""


class Refused(Exception):
    """The controller refused a command (`code`: unknown_station, out_of_range, busy, estop, fault, ...).

    Nothing was started. Communication failures are not refusals: they show as a fault in `read_state`.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Goto:
    station: str


@dataclass(frozen=True)
class Move:
    delta_mm: tuple[float, float, float]  # along the current station's robot base axes
    speed_mm_s: float


@dataclass(frozen=True)
class Path:
    """Blended relative segments: (delta_mm along the robot base axes, speed cap mm/s) each."""

    segments: tuple[tuple[tuple[float, float, float], float], ...]


@dataclass(frozen=True)
class Servo:
    """One cycle's setpoint of a servo motion (the first starts it): offset from the station's nominal pose
    and feed-forward velocity along the robot base axes, and the speed cap."""

    target_mm: tuple[float, float, float]
    velocity_mm_s: tuple[float, float, float]
    speed_mm_s: float


@dataclass(frozen=True)
class Stop:
    pass


StageCommand = Goto | Move | Path | Servo | Stop


@dataclass
class StageReading:
    """What the controller reports (its last answer, when it does not answer: see `connected`)."""

    station: str
    offset_mm: list[float]
    velocity_mm_s: list[float]
    moving: bool
    enabled: bool = True
    fault: str | None = None
    connected: bool = True
    info: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class BackendContext:
    """What a backend may use from its service: the bus session (the sim link) and the keys."""

    session: Any
    keys: Keys


class StageBackend(ABC):
    """The stage's motion controller. Every method is called from the control thread only.

    `send_command` starts (goto, move, path, servo) or stops a motion and returns the started motion's duration
    (0 for a servo, which runs until stopped; each later `Servo` replaces its setpoint); a refusal raises
    `Refused`. After any command, `read_state` returns that command's reply (no second
    exchange); otherwise it polls, which is the controller's keepalive: the controller stops by itself
    when the host falls silent while moving (its side of the deadman). A backend whose controller cannot
    blend a path, or has no streaming setpoint mode for a servo, refuses it (`Refused("unsupported", ...)`)
    rather than run it as something else. A lost
    link, a controller restart or a controller fault show as `fault` and stay latched until `clear_fault`
    (then the stage holds).
    """

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def disconnect(self) -> None: ...

    @abstractmethod
    def read_state(self) -> StageReading: ...

    @abstractmethod
    def send_command(self, cmd: StageCommand) -> float: ...

    @abstractmethod
    def estop(self) -> None:
        """Stop at once (maximum deceleration) and hold; latched in the controller until `clear_fault`."""

    @abstractmethod
    def enable(self) -> None: ...

    @abstractmethod
    def disable(self) -> None:
        """Stop and de-energise (a simulated stage only stops)."""

    @abstractmethod
    def clear_fault(self) -> None:
        """Clear the controller's latch and the backend's own; a fault whose cause persists comes back."""

    def failing(self) -> bool:
        """An exchange failed since the last good one and the loss is not latched yet: the service then polls
        at its control rate even at rest, so `max_failures` in a row take as long as while moving."""
        return False


def _make_sim(cfg: BackendConfig, ctx: BackendContext) -> StageBackend:
    from .sim import SimStageBackend

    assert isinstance(cfg, SimBackendConfig)
    return SimStageBackend(cfg, ctx)


def _make_serial(cfg: BackendConfig, ctx: BackendContext) -> StageBackend:
    from .serial import SerialStageBackend

    assert isinstance(cfg, SerialBackendConfig)
    return SerialStageBackend(cfg)


# The explicit registry: the config's `[backend].type` string -> factory (imports only the one chosen).
REGISTRY: dict[str, Callable[[BackendConfig, BackendContext], StageBackend]] = {
    "sim": _make_sim,
    "serial": _make_serial,
}


def backend_type(cfg: BackendConfig) -> str:
    return type_tag(cfg)


def create_backend(cfg: BackendConfig, ctx: BackendContext) -> StageBackend:
    return pick(REGISTRY, cfg, "stage backend", BackendError)(cfg, ctx)
