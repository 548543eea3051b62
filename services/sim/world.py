"""World physics: the true robot on its stage, the suction seal, swab contact, insertion and break-off."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from services.interfaces.sim import (
    HeadPiece,
    SwabStatus,
    WorldState,
)
from services.robot_model import model as m
from services.robot_model.robot import RobotModel
from services.station import geometry as g
from services.station.geometry import FloatArray
from services.station.station import Station

from .contacts import angle, mouth, release, swab_contacts
from .loadcell import LoadCell, LoadCellParams
from .patient import MovingPatient, PatientMotion, PatientParams
from .snapshot import snapshot
from .stage import BaseStage, StageParams
from .truth import ModelError, TrueRobot
from .wall import Wall, WallContact

# A pressure this close to where it tends is there (the board's noise is 0.1 kPa, its resolution coarser).
SETTLED_KPA = 1e-6


@dataclass
class Swab:
    id: str
    slot: int
    pose: FloatArray  # world, handle-end frame, z toward the head
    length: float
    status: SwabStatus = SwabStatus.IN_HOLDER
    broken: bool = False
    head: HeadPiece | None = None
    tube: str | None = None
    insertion: float = 0.0
    bend_deg: float = 0.0
    sampled: bool = False
    contact_s: float = 0.0
    peak_force: float = 0.0
    grip: FloatArray | None = None  # cup -> swab while held

    def tip(self) -> FloatArray:
        return g.apply(self.pose, [0.0, 0.0, self.length])


@dataclass
class Contacts:
    force: dict[str, float] = field(default_factory=dict)  # axial force per source, N
    collisions: set[str] = field(default_factory=set)


class World:
    """Deterministic physics stepped by the caller; `snapshot` turns it into a `WorldState`."""

    def __init__(
        self, station: Station, model: RobotModel, error: ModelError, stage: StageParams, start: str,
        seal_failures: int = 0, patient: PatientParams | None = None, force_sensor: LoadCellParams | None = None,
    ) -> None:
        self.st = station
        self.model = model
        self.robot = TrueRobot(model, error)
        self.stage = BaseStage(station, stage, start)
        self.cables = m.cable_lengths(model, np.zeros(4))
        self.alpha_model = np.zeros(4)
        self.alpha_true, self.tip_base = self.robot.tip_from_cables(self.cables)
        self.motor_stamp_ns = 0
        self.motor_seq = 0
        self.pump_on = False
        self.vent_open = False
        self.pressure = 0.0
        self.sealed = False
        self.force = 0.0
        self.contact: str | None = None
        self.swabs = [Swab(f"s{i + 1}", i, p.copy(), station.cfg.swab.length_mm) for i, p in enumerate(station.slots)]
        self.collisions = 0
        self.last_collision: str | None = None
        self._colliding: set[str] = set()
        self.events: list[str] = []
        # Fault injection: the first N grasps leak (a fouled cup lip); each attempt ends when the pump stops.
        self.seal_failures_left = seal_failures
        self._leaking_attempt = False
        # Pure geometry of a still robot on a still stage, kept by the inputs it depends on (by value, so an
        # in-place change cannot go unseen): the physics steps 100 times a second, mostly at rest.
        self._cup_offset = self.robot.tool_offset(0.0)
        self._to_patient = g.inv(station.patient)
        self._to_rack = g.inv(station.rack)
        self.target = station.target()  # the throat's target point and normal (moved with a moving patient)
        # The moving patient, the compliant wall and the load cell (docs/sim.md), each None when off; t_s is the
        # world's time (the sum of the steps' dt), the one the head motion is a function of.
        pp = patient or PatientParams()
        self.t_s = 0.0
        self.patient = MovingPatient(station, PatientMotion(pp.motion) if pp.motion.enabled else None)
        self.markers = station.markers  # the fiducials where they are now (the patient's moves with the head)
        self.wall = Wall(pp.wall, station.cfg.patient.stiffness_n_per_mm) if pp.wall.enabled else None
        self.wall_contact: WallContact | None = None
        self.load_cell = LoadCell(force_sensor) if force_sensor is not None and force_sensor.enabled else None
        self.rim_items = list(station.tube_rims.items())
        self.rack_half = np.asarray(station.cfg.rack.size_mm) / 2
        self.rims = np.array([rim for _, rim in self.rim_items], dtype=np.float64).reshape(-1, 3)
        self._poses: tuple[tuple[bytes, float, bytes], FloatArray, FloatArray, FloatArray] | None = None
        self._seal: tuple[tuple[object, ...], Swab | None, dict[str, float]] | None = None
        self.snap_cache: dict[str, tuple[Any, Any]] = {}  # snapshot.py's parts, by their inputs
        self._fixed: tuple[object, ...] | None = None  # the state a step last left unchanged (step skips it)
        # Counts what may have changed the world: every step run (not skipped at a fixed point), every applied
        # input. Equal counts and a fixed point: the world is exactly as it was (the service's rest).
        self.changes = 0

    # --- inputs ---------------------------------------------------------------------------------
    def set_cables(self, cable_mm: npt.ArrayLike, stamp_ns: int = 0, seq: int = 0) -> None:
        """A new motor state; raises CableLengthError (the shape stays) for impossible lengths."""
        L = np.asarray(cable_mm, dtype=np.float64)
        if self.cables is not None and L.shape == self.cables.shape and np.array_equal(L, self.cables):
            # A motor set at rest repeats its lengths exactly (integer steps): the shape is the one computed.
            self.motor_stamp_ns, self.motor_seq = stamp_ns, seq
            return
        a_true, tip = self.robot.tip_from_cables(L)
        self.alpha_model = self.robot.cable_fk.alpha(L, tol_mm=2.0)
        self.cables, self.alpha_true, self.tip_base = L, a_true, tip
        self.motor_stamp_ns, self.motor_seq = stamp_ns, seq
        self.changes += 1

    def set_pneumatics(self, pump_on: bool, vent_open: bool) -> None:
        if self.pump_on and not pump_on and self._leaking_attempt:
            self.seal_failures_left -= 1
            self._leaking_attempt = False
        self.pump_on, self.vent_open = pump_on, vent_open
        self.changes += 1

    # --- poses ----------------------------------------------------------------------------------
    def poses(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(base, tip, cup) world poses, computed again only when the stage or the robot shape changed.

        Shared arrays: callers must not modify them.
        """
        st = self.stage
        key = (self.tip_base.tobytes(), float(st.yaw), np.asarray(st.pos, dtype=np.float64).tobytes())
        if self._poses is None or self._poses[0] != key:
            base = st.base_pose()
            tip = base @ self.tip_base
            self._poses = (key, base, tip, tip @ self._cup_offset)
        return self._poses[1], self._poses[2], self._poses[3]

    def tip_world(self) -> FloatArray:
        return self.poses()[1].copy()

    def cup_world(self) -> FloatArray:
        """The cup end (tool point without a swab), z along the tool axis."""
        return self.poses()[2].copy()

    def held(self) -> Swab | None:
        return next((s for s in self.swabs if s.status is SwabStatus.HELD), None)

    def swab(self, sid: str) -> Swab:
        return next(s for s in self.swabs if s.id == sid)

    def tube_free_depth(self, tube: str, exclude: Swab | None = None) -> float:
        """Rim to the top of what a tube already holds (a broken-off head, a whole swab): tubes are consumed."""
        fill = 0.0
        for s in self.swabs:
            if s is exclude:
                continue
            if s.head is not None and s.head.tube == tube:
                fill = max(fill, s.head.length_mm)
            elif s.status is SwabStatus.IN_TUBE and s.tube == tube:
                fill = max(fill, s.insertion)
        return max(0.0, self.st.cfg.rack.inner_depth_mm - fill)

    # --- stepping -------------------------------------------------------------------------------
    def step(self, dt: float) -> list[str]:
        """Advance dt seconds; returns the events of this step (also kept in `events`)."""
        before = self._still_state()
        if before is not None and before == self._fixed:
            return []  # a fixed point of the physics: this step would change nothing either
        ev = self._step(dt)
        self.changes += 1
        after = self._still_state() if not ev else None
        self._fixed = after if after is not None and after == before else None
        return ev

    def at_fixed_point(self) -> bool:
        """Whether the next step would be skipped: it would change nothing, whatever its dt."""
        return self._fixed is not None and self._still_state() == self._fixed

    def _still_state(self) -> tuple[object, ...] | None:
        """Everything a step reads and writes, for a world where nothing can depend on dt (the stage at rest,
        no swab held: no contact time accumulates; the pressure at its target); else None.

        Two equal states with a step between them that changed nothing are a fixed point: every later step
        from the same state changes nothing too, whatever its dt.
        """
        if self.stage.moving or any(s.status is SwabStatus.HELD for s in self.swabs) \
                or self.pressure != self._pressure_target()[0] or self.patient.motion is not None \
                or self.load_cell is not None:
            return None
        st = self.stage
        return (self.tip_base.tobytes(), float(st.yaw), np.asarray(st.pos, dtype=np.float64).tobytes(),
                self.pump_on, self.vent_open, self.pressure, self.sealed, self.force, self.contact,
                self.seal_failures_left, self._leaking_attempt, self.collisions, frozenset(self._colliding),
                *((s.status, s.broken, s.pose.tobytes()) for s in self.swabs))

    def _step(self, dt: float) -> list[str]:
        ev: list[str] = []
        self.t_s += dt
        if self.patient.motion is not None:
            self.patient.at(self.t_s)
            self._to_patient, self.target, self.markers = g.inv(self.patient.pose), self.patient.target, \
                self.patient.markers
        if self.stage.step(dt):
            ev.append(f"stage arrived at {self.stage.name} offset {self.stage.offset().round(2).tolist()}")
        cup = self.poses()[2]
        held = self.held()
        c = Contacts()
        if held is not None:
            held.pose = cup @ held.grip  # type: ignore[operator]
            candidate: Swab | None = held
        else:
            candidate = self._seal_candidate(cup, c)
            if candidate is not None and self.seal_failures_left > 0 and self.pump_on:
                if not self._leaking_attempt:
                    ev.append(f"injected seal failure on {candidate.id} ({self.seal_failures_left} left)")
                self._leaking_attempt = True
                candidate = None
        self.sealed = candidate is not None
        self._pressure(dt)
        if held is None and candidate is not None and self.pressure <= self.st.cfg.cup.hold_kpa:
            candidate.status, candidate.grip, candidate.tube = SwabStatus.HELD, g.inv(cup) @ candidate.pose, None
            candidate.insertion = 0.0
            held = candidate
            ev.append(f"picked up {held.id}")
        elif held is not None and self.pressure > self.st.cfg.cup.release_kpa:
            ev.append(release(self, held))
            held = None
        # The held swab's tip once per step (both contact checks read it), again only after a break shortened it.
        tip = held.tip() if held is not None else None
        if held is not None and tip is not None and not held.broken:
            swab_contacts(self, held, tip, dt, c, ev)
            if held.broken:
                tip = held.tip()
        elif self.wall is not None:
            self.wall.forget()  # no tip to follow: the next contact starts without a rate
            self.wall_contact = None
        mouth(self, cup, held, tip, c)
        self.force = float(sum(c.force.values()))
        self.contact = max(c.force, key=lambda k: c.force[k]) if c.force else None
        if held is not None:
            held.peak_force = max(held.peak_force, self.force)
        if self.load_cell is not None:
            self.load_cell.step(self.t_s, dt, self.force)
        for kind in sorted(c.collisions - self._colliding):
            self.collisions += 1
            self.last_collision = kind
            ev.append(f"collision: {kind}")
        self._colliding = c.collisions
        if ev:
            self.events = (self.events + ev)[-32:]
        return ev

    def _pressure_target(self) -> tuple[float, float]:
        """(kPa the cup tends to, time constant s) for the valves and the seal as they are."""
        cup = self.st.cfg.cup
        if self.vent_open:
            return 0.0, cup.vent_tau_s
        if self.pump_on:
            return (cup.vacuum_kpa, cup.pump_tau_s) if self.sealed else (cup.open_kpa, cup.vent_tau_s)
        # Pump off, valve closed: a sealed cup leaks back slowly; an open one equalises at once.
        return 0.0, (cup.leak_tau_s if self.sealed else cup.vent_tau_s)

    def _pressure(self, dt: float) -> None:
        target, tau = self._pressure_target()
        self.pressure += (target - self.pressure) * (1.0 - math.exp(-dt / tau))
        if abs(target - self.pressure) < SETTLED_KPA:
            # Settled: the exponential would creep on through denormals for minutes, so a cup at rest
            # would never look still (sim/world keeps its full rate while anything changes).
            self.pressure = target

    def _seal_candidate(self, cup: FloatArray, c: Contacts) -> Swab | None:
        """A free standing swab whose handle end the cup sits on within tolerance; adds the press force."""
        # Geometry only: the same cup over the same swabs gives the same answer (a robot at rest).
        key = (cup.tobytes(), *((s.status, s.broken, s.pose.tobytes()) for s in self.swabs))
        if self._seal is None or self._seal[0] != key:
            press = Contacts()
            self._seal = (key, self._seal_geometry(cup, press), press.force)
        _, found, force = self._seal
        for k, v in force.items():
            c.force[k] = c.force.get(k, 0.0) + v
        return found

    def _seal_geometry(self, cup: FloatArray, c: Contacts) -> Swab | None:
        cfg, sw = self.st.cfg.cup, self.st.cfg.swab
        found = None
        for s in self.swabs:
            if s.broken or s.status not in (SwabStatus.IN_HOLDER, SwabStatus.IN_TUBE):
                continue
            z = s.pose[:3, 2]
            r = cup[:3, 3] - s.pose[:3, 3]
            axial = float(r @ z)  # > 0: the cup is pressed onto the handle (bellows compressed)
            lateral = float(np.linalg.norm(r - axial * z))
            if axial > 0 and lateral <= cfg.radius_mm + sw.shaft_diameter_mm / 2:
                c.force["handle"] = c.force.get("handle", 0.0) + cfg.stiffness_n_per_mm * axial
            # The angle only for a cup close enough to seal (it was computed for every swab at every step).
            if lateral <= cfg.seal_lateral_mm and axial >= -cfg.seal_gap_mm \
                    and math.degrees(angle(cup[:3, 2], z)) <= cfg.seal_angle_deg:
                found = s
        return found

    # --- output ---------------------------------------------------------------------------------
    def snapshot(self, stamp_ns: int, seq: int) -> WorldState:
        return snapshot(self, stamp_ns, seq)
