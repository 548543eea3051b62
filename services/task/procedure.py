"""The procedure's parameters (`configs/procedure.toml`): distances, speeds, force window, retries, timeouts."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from .forcectl import ForceControl
from .mouthmotion import MouthTracking

Pos = Annotated[float, msgspec.Meta(gt=0.0, le=1_000.0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0, le=1_000.0)]
Coord = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]
Offset = Annotated[list[Coord], msgspec.Meta(min_length=3, max_length=3)]
Kpa = Annotated[float, msgspec.Meta(ge=-200.0, le=0.0)]
ForceN = Annotated[float, msgspec.Meta(ge=0.0, le=50.0)]
Count = Annotated[int, msgspec.Meta(ge=0, le=100)]
TimeoutS = Annotated[float, msgspec.Meta(gt=0.0, le=600.0)]
Deg = Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]


class Motion(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    speed_mm_s: Pos = 25.0
    accel_mm_s2: Pos = 60.0
    slow_speed_mm_s: Pos = 8.0
    joint_speed_rad_s: Annotated[float, msgspec.Meta(gt=0.0, le=5.0)] = 0.6
    joint_accel_rad_s2: Annotated[float, msgspec.Meta(gt=0.0, le=20.0)] = 1.5
    rate_hz: Annotated[float, msgspec.Meta(ge=10.0, le=500.0)] = 50.0
    base_speed_mm_s: Pos = 20.0
    # Stage moves away from the patient with nothing in contact (placements over the holder and the rack,
    # the descent to the contact zone, the lift above the sleeve, the clear after the release).
    free_speed_mm_s: Pos = 50.0
    # Waiting for a motion's `done` event: its planned duration plus this.
    margin_s: TimeoutS = 3.0

    def __post_init__(self) -> None:
        # The contact speed is the slowest of the stage's: every contact segment is capped by it.
        if self.slow_speed_mm_s > min(self.base_speed_mm_s, self.free_speed_mm_s):
            raise ValueError(f"slow_speed_mm_s {self.slow_speed_mm_s} is above base_speed_mm_s "
                             f"{self.base_speed_mm_s} or free_speed_mm_s {self.free_speed_mm_s}")


class Timeouts(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    services_s: TimeoutS = 10.0
    homing_s: TimeoutS = 60.0
    locate_s: TimeoutS = 3.0
    seal_s: TimeoutS = 2.0
    release_s: TimeoutS = 2.0
    base_s: TimeoutS = 60.0
    confirm_s: TimeoutS = 300.0
    query_s: TimeoutS = 10.0


class Locate(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    # A detection older than this (message clock) is stale and is not used.
    max_age_s: TimeoutS = 1.0
    max_reprojection_px: Pos = 3.0
    # Re-locate attempts (with a fresh wait each) before the step fails.
    retries: Count = 2


Alpha4 = Annotated[list[Deg], msgspec.Meta(min_length=4, max_length=4)]


class Pick(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    station: str = "swab_holder"
    # The arm's configuration when the base arrives: the camera looks at the object's marker from there.
    survey_alpha_deg: Alpha4 = msgspec.field(default_factory=lambda: [0.0, 45.0, 0.0, 45.0])
    object_id: str = "swab_holder"
    # Handle ends of the swab slots, in the holder marker's frame (z out of the marker face).
    # The inventory (ledger database) says which slot a run takes.
    slots_mm: Annotated[list[Offset], msgspec.Meta(min_length=1, max_length=64)] = msgspec.field(
        default_factory=lambda: [[-40.0, 0.0, 110.0]])
    approach_mm: Pos = 30.0
    # The descent's last part before the handle, at the contact speed (then press_mm past it); the rest fast.
    contact_mm: NonNeg = 5.0
    press_mm: NonNeg = 1.0  # past first contact, to compress the cup lip
    seal_kpa: Kpa = -20.0  # at or below this gauge pressure the seal is good
    lift_mm: Pos = 120.0
    # The lift's first part, the swab still in its holder sleeve, at base_speed_mm_s; the rest fast.
    sleeve_mm: NonNeg = 40.0
    retries: Count = 2

    def __post_init__(self) -> None:
        _within("pick.contact_mm", self.contact_mm, "approach_mm", self.approach_mm)
        _within("pick.sleeve_mm", self.sleeve_mm, "lift_mm", self.lift_mm)


class ServoLoop(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """`[sample.servo]`: the regulated sampling's loop around the regulator (services/task/contact.py)."""

    # The fast guarded insertion (base_speed_mm_s) ends this short of the nominal wall; the regulator seeks on.
    seek_mm: NonNeg = 8.0
    # The stage's servo: every setpoint within this box (half-width per axis) around where the servo starts.
    travel_mm: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 30.0
    # The lateral setpoint (the mouth's lateral motion plus the stroke) moves at most this fast.
    lateral_speed_mm_s: Pos = 25.0
    # A cycle at force stamp t uses the tracks published by t - track_margin_s (their delivery's bound): which
    # tracks a cycle sees then depends on stamps, not on arrival order (a replay feeds the same ones).
    track_margin_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.03
    # Without a usable track (lost, or none fresh): hold the mouth's lateral following (the strokes go on),
    # keep regulating the force (no feed-forward), at most this long; then retract and abort. Long enough for
    # the whole contact: the tip camera loses the bite block's marker from ~80 mm past the entry on, so deep
    # in the mouth the loop always holds (docs/task-machine.md "Regulated sampling").
    track_hold_s: Annotated[float, msgspec.Meta(gt=0.0, le=30.0)] = 10.0
    # After the strokes: back off this far from the first contact, relative to the tracked mouth, before the
    # stage stops (more than the head's axial sway, so the wall cannot reach the stopped swab).
    standoff_mm: Pos = 15.0
    # The whole loop (seek, strokes, back-off) within this of the message clock, else abort.
    timeout_s: TimeoutS = 30.0


class Sample(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    station: str = "patient"
    survey_alpha_deg: Alpha4 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    object_id: str = "patient"
    confirm: bool = False  # wait for the operator's `confirm` before entering the mouth
    # Mouth entry in the bite-block marker's frame; the insertion axis is the marker's -z.
    entry_mm: Offset = msgspec.field(default_factory=lambda: [30.0, 0.0, 0.0])
    approach_mm: Pos = 20.0
    nominal_depth_mm: Pos = 100.0  # entry to the posterior pharyngeal wall
    # One guarded insertion (services/task/guarded.py): at base_speed_mm_s to this short of the nominal
    # wall, then at the contact speed; the first force reading at or above force_min_n stops the stage.
    contact_mm: NonNeg = 10.0
    max_extra_mm: NonNeg = 12.0  # beyond nominal, searching for contact
    force_min_n: ForceN = 0.3
    force_max_n: ForceN = 1.5
    force_limit_n: ForceN = 2.0
    strokes: Count = 3
    stroke_mm: NonNeg = 3.0
    dwell_s: NonNeg = 1.2  # contact time per stroke inside the window, from the stroke's start
    # The withdrawal after a fault or an abort with the swab in the mouth: slow, along the measured axis.
    withdraw_speed_mm_s: Pos = 5.0
    # The force regulator's setpoint, gains and limits (services/task/forcectl.py; mode "regulated").
    force_control: ForceControl = msgspec.field(default_factory=ForceControl)
    # The mouth's position and velocity from tool/track (services/task/mouthmotion.py).
    tracking: MouthTracking = msgspec.field(default_factory=MouthTracking)
    # "guarded": the guarded insertion and open-loop strokes (recordings before issue 15 replay with it);
    # "regulated": the force loop on the stage's servo, following the tracked mouth (services/task/contact.py).
    mode: Literal["guarded", "regulated"] = "guarded"
    servo: ServoLoop = msgspec.field(default_factory=ServoLoop)

    def __post_init__(self) -> None:
        self.force_control.check_window(self.force_min_n, self.force_max_n, self.force_limit_n)
        _within("sample.contact_mm", self.contact_mm, "approach_mm + nominal_depth_mm",
                self.approach_mm + self.nominal_depth_mm)


class IntoTube(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    station: str = "tube_rack"
    survey_alpha_deg: Alpha4 = msgspec.field(default_factory=lambda: [0.0, 45.0, 0.0, 45.0])
    object_id: str = "tube_rack"
    # Tube rims in the rack marker's frame, in the order runs fill them (the inventory says which are free).
    tubes: Annotated[dict[str, Offset], msgspec.Meta(min_length=1, max_length=64)] = msgspec.field(
        default_factory=lambda: {"t1": [-50.0, 0.0, 40.0]})
    approach_mm: Pos = 20.0
    depth_mm: Pos = 88.0  # swab tip below the rim: past the 80 mm break point, above the bottom
    # At the contact speed: the tip's passage through the rim (from contact_mm above it to contact_mm
    # below it) and the last settle_mm to the depth; above the rim at free_speed_mm_s, the shaft inside at
    # base_speed_mm_s (as the mouth's insertion short of the wall).
    contact_mm: NonNeg = 5.0
    settle_mm: NonNeg = 5.0

    def __post_init__(self) -> None:
        _within("into_tube.contact_mm", self.contact_mm, "approach_mm", self.approach_mm)
        _within("into_tube.contact_mm + settle_mm", self.contact_mm + self.settle_mm, "depth_mm", self.depth_mm)


class BreakOff(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    step_deg: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 2.5
    max_bend_deg: Annotated[float, msgspec.Meta(gt=0.0, le=60.0)] = 40.0
    # The break shows as the bending reaction on the force sensor falling below this after a rise above it.
    force_drop_n: ForceN = 0.15
    # The rim compensation runs as long as the tilt it compensates (the swab pivots on the rim instead of
    # sliding along it), at the contact speed at least and at most this.
    max_compensation_mm_s: Pos = 20.0


class Release(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    clear_mm: Pos = 40.0
    released_kpa: Kpa = -3.0  # at or above this gauge pressure the handle is free


def _within(name: str, value: float, limit_name: str, limit: float) -> None:
    if value > limit:
        raise ValueError(f"{name} {value} is beyond {limit_name} {limit}")


class ProcedureConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    name: str = "nucleic-acid"
    required_services: list[str] = msgspec.field(default_factory=lambda: ["kinematics", "motors", "vision", "platform"])
    home_station: str = "home"
    motion: Motion = msgspec.field(default_factory=Motion)
    timeouts: Timeouts = msgspec.field(default_factory=Timeouts)
    locate: Locate = msgspec.field(default_factory=Locate)
    pick: Pick = msgspec.field(default_factory=Pick)
    sample: Sample = msgspec.field(default_factory=Sample)
    into_tube: IntoTube = msgspec.field(default_factory=IntoTube)
    break_off: BreakOff = msgspec.field(default_factory=BreakOff)
    release: Release = msgspec.field(default_factory=Release)
