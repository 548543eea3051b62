"""What one run knows and the steps read and write: its ids, its mark, the poses it measured, the gate."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.common.keys import Keys

from .ops import StepFailed
from .procedure import ProcedureConfig
from .window import StampWindow
from .world import World

# The swab counts as inside the mouth once its tip is less than this in front of the entry plane: the
# measurement (stage offset) is good to a fraction of a millimetre, the margin covers the swab head.
MOUTH_MARGIN_MM = 2.0


@dataclass(frozen=True)
class Mouth:
    """The mouth as located in go_to_patient: where the stage was with the tool at the approach point."""

    station: str
    axis: np.ndarray  # unit, into the mouth, robot base axes
    approach_offset: np.ndarray  # stage offset (station frame) with the tool point at the approach point
    approach_mm: float  # approach point to the entry plane

    def insertion_mm(self, offset: np.ndarray) -> float:
        """How far the tool point is past the entry plane (negative: in front of it)."""
        return float((np.asarray(offset) - self.approach_offset) @ self.axis) - self.approach_mm


@dataclass
class Gate:
    """The operator's confirmation gate: a `confirm` counts only while it waits, and is never latched."""

    waiting: bool = False
    confirmed: bool = False

    def open(self) -> None:
        self.waiting, self.confirmed = True, False

    def close(self) -> None:
        self.waiting, self.confirmed = False, False


@dataclass
class Services:
    """The runner's facilities a step may use (never the runner itself)."""

    params: ProcedureConfig
    keys: Keys
    world: World
    window: StampWindow
    next_id: Callable[[], str]
    note: Callable[[str], None]
    stops_settled: Callable[[], bool]
    stops_failed: Callable[[], list[str]]
    stop_stamps: Callable[[], list[int]]
    consume_slot: Callable[[int, str], None]
    consume_tube: Callable[[str], None]
    record_mouth: Callable[[Mouth], None] = lambda _m: None
    seq: Callable[[str], int] = lambda _k: 0  # the node's per-key sequence of what the runner publishes


@dataclass
class RunContext:
    """One run: created at `start` (or empty before the first), read and written by the steps."""

    svc: Services
    run_id: str | None = None
    sample_id: str | None = None
    patient_ref: str | None = None  # the patient's pseudonym; the id itself is only in the ledger row
    slot: int | None = None  # the holder slot this run takes
    tube: str | None = None  # the tube this run fills
    phase: str = ""
    # The deterministic "now" of the steps: the stamp of the last reply or input a step acted on (never
    # the arrival-dependent clock), so that a replay picks the same inputs (see moves.mark).
    mark: int = 0
    alpha_cmd: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    # The model's tool pose per (alpha, swab held), as the kinematics service answered it in this run.
    fk_cache: dict[tuple[tuple[float, ...], bool], np.ndarray] = field(default_factory=dict)
    stage_paths: bool = True  # the stage blends paths (False once it answered `unsupported`)
    base_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # from its station's nominal pose
    base_station: str | None = None
    base_stamp_ns: int = 0  # of the reply the offset came from
    mouth: Mouth | None = None
    # The bite block's marker where go_to_patient located it, in the station frame (base-frame position plus
    # the stage offset then): the force loop follows the mouth's displacement from it (contact.py).
    mouth_seen_mm: np.ndarray | None = None
    entered: bool = False  # the insertion has begun and no withdrawal has ended it
    rim: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.array([0.0, 0.0, 1.0]))
    rim_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gate: Gate = field(default_factory=Gate)
    rearmed: str | None = None  # the operator re-armed before this run (why): preflight clears the latches
    # Set on a restart after an interrupted run whose swab may be in the mouth (interrupted.describe).
    interrupted: str | None = None
    latches_handled: bool = False  # preflight has seen the devices unlatched (until then it judges them)

    # --- facilities ---------------------------------------------------------------------------------
    @property
    def params(self) -> ProcedureConfig:
        return self.svc.params

    @property
    def keys(self) -> Keys:
        return self.svc.keys

    @property
    def world(self) -> World:
        return self.svc.world

    def next_id(self) -> str:
        return self.svc.next_id()

    def note(self, text: str) -> None:
        self.svc.note(text)

    def set_phase(self, text: str) -> None:
        self.phase = text

    def check_stamp(self, stamp_ns: int, what: str) -> None:
        """A reply's stamp becomes the mark: one outside the window fails the step instead."""
        why = self.svc.window.reason(stamp_ns, reply=True)
        if why is not None:
            raise StepFailed("bad_stamp", f"{what}: {why}")

    # --- the swab and the mouth ---------------------------------------------------------------------
    def stage_measured(self) -> tuple[int, str, np.ndarray] | None:
        """The newest measured stage position: base/state or a base reply, whichever is newer."""
        st = self.world.base
        best = None if st is None else (st.stamp_ns, st.station, np.asarray(st.offset_mm, dtype=float))
        if self.base_station is not None and (best is None or self.base_stamp_ns > best[0]):
            best = (self.base_stamp_ns, self.base_station, self.base_offset)
        return best

    def insertion_mm(self) -> float | None:
        """The measured insertion past the mouth's entry plane (None: not at the patient, or unknown)."""
        if self.mouth is None:
            return None
        m = self.stage_measured()
        if m is None or m[1] != self.mouth.station:
            return None
        return self.mouth.insertion_mm(m[2])

    def may_be_in_mouth(self) -> bool:
        """True unless measured out: once the insertion began, only a measurement in front of the entry
        plane (or at another station) says the swab is out."""
        if self.mouth is None:
            return self.interrupted is not None  # where the swab is was never measured: it may be inside
        m = self.stage_measured()
        if m is None:
            return self.entered
        if m[1] != self.mouth.station:
            return False
        return self.mouth.insertion_mm(m[2]) > -MOUTH_MARGIN_MM
