"""World physics in-process: seal and drop, contact force, insertion and break-off, model error (the stage:
tests/test_sim_stage.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.interfaces.sim import SwabStatus
from services.robot_model import model as m
from services.robot_model.robot import load_model
from services.sim.reach import pose_for
from services.sim.stage import StageParams
from services.sim.truth import ModelError, TrueRobot
from services.sim.world import World
from services.station import geometry as g
from services.station.station import load_station

from .conftest import ROOT

MODEL = load_model(ROOT / "configs/robot.toml")
STATION = load_station(ROOT / "configs/station.toml")
EXACT = ModelError(pretension_mm=[0.0] * 8, bend_gain=0.0, sag_rad_per_m=0.0)
DOWN = np.radians([0.0, 45.0, 0.0, 45.0])


def world(start: str, error: ModelError = EXACT) -> World:
    return World(STATION, MODEL, error, StageParams(), start)


def place(w: World, point, direction, swab_held: bool, alpha0=DOWN) -> None:
    """Put the tool point (cup end, or swab tip) at a world pose: robot for the axis, stage for the rest."""
    a, pos = pose_for(STATION, MODEL, w.stage.stage_pose(), np.asarray(point, float), np.asarray(direction, float),
                      swab_held, np.asarray(alpha0, float))
    w.stage.pos = pos  # a teleport: the stage's own motion is tested separately
    w.set_cables(m.cable_lengths(MODEL, a))


def run(w: World, seconds: float, dt: float = 0.005) -> list[str]:
    ev: list[str] = []
    for _ in range(round(seconds / dt)):
        ev += w.step(dt)
    return ev


def hold_swab(w: World, sid: str = "s1") -> None:
    """Start with a swab on the cup (swab frame = cup frame) and the pump holding it."""
    s = w.swab(sid)
    s.status, s.grip = SwabStatus.HELD, np.eye(4)
    w.set_pneumatics(True, False)
    w.pressure = STATION.cfg.cup.vacuum_kpa
    w.step(0.001)


def test_seal_pickup_lift_and_drop():
    w = world("swab_holder")
    slot = STATION.slots[2]
    # 1 mm onto the handle: the bellows press with stiffness * 1 mm.
    place(w, slot[:3, 3] + slot[:3, 2] * 1.0, slot[:3, 2], False)
    w.step(0.005)
    assert w.sealed and w.force == pytest.approx(STATION.cfg.cup.stiffness_n_per_mm * 1.0, abs=1e-6)
    assert w.contact == "handle"
    w.set_pneumatics(True, False)
    tau = STATION.cfg.cup.pump_tau_s
    ev = run(w, tau)
    # First-order pump-down: 1 - 1/e of the vacuum after one time constant; the swab is picked up
    # as soon as the vacuum passes hold_kpa.
    assert w.pressure == pytest.approx(STATION.cfg.cup.vacuum_kpa * (1 - math.exp(-1)), rel=0.02)
    assert "picked up s3" in ev and w.held() is w.swab("s3")
    # Lift the stage 60 mm: the swab follows the cup and leaves its sleeve.
    w.stage.pos = w.stage.pos + np.array([0.0, 0.0, 60.0])
    w.step(0.005)
    s = w.swab("s3")
    # The handle end stays 1 mm inside the cup, where the seal caught it.
    np.testing.assert_allclose(s.pose[:3, 3], w.cup_world()[:3, 3] - slot[:3, 2] * 1.0, atol=1e-6)
    assert s.pose[2, 3] == pytest.approx(slot[2, 3] + 60.0, abs=1e-6)
    # Vent: the pressure returns to ambient and the swab falls.
    w.set_pneumatics(False, True)
    ev = run(w, 0.3)
    assert "dropped s3" in ev and w.swab("s3").status is SwabStatus.DROPPED
    assert abs(w.pressure) < 0.5 and w.held() is None and not w.sealed


def test_no_seal_beside_the_handle_and_release_back_into_holder():
    w = world("swab_holder")
    slot = STATION.slots[0]
    place(w, slot[:3, 3] + np.array([4.0, 0.0, 0.0]), slot[:3, 2], False)
    w.set_pneumatics(True, False)
    run(w, 0.5)
    assert not w.sealed and w.held() is None
    assert w.pressure == pytest.approx(STATION.cfg.cup.open_kpa, abs=0.05)
    place(w, slot[:3, 3] + slot[:3, 2] * 0.5, slot[:3, 2], False)
    run(w, 0.5)
    assert w.held() is w.swab("s1")
    # Pump off without venting: the sealed cup leaks slowly and the swab stays a while.
    w.set_pneumatics(False, False)
    run(w, 0.3)
    assert w.held() is w.swab("s1")
    w.set_pneumatics(False, True)
    ev = run(w, 0.3)
    assert "released s1 back into the holder" in ev and w.swab("s1").status is SwabStatus.IN_HOLDER


def test_contact_force_on_the_throat_and_sampling():
    w = world("patient")
    hold_swab(w)
    target, n = STATION.target()
    k = STATION.cfg.patient.stiffness_n_per_mm
    place(w, target + n * 5.0, -n, True, np.zeros(4))
    w.step(0.005)
    assert w.force == 0.0 and w.contact is None
    place(w, target - n * 4.0, -n, True, np.zeros(4))
    w.step(0.005)
    assert w.force == pytest.approx(k * 4.0, rel=1e-6) and w.contact == "throat"
    # Tilted 5 deg (more would hit the bite block): the same penetration pushes back less along the axis.
    d = g.rot_axis([0, 0, 1], math.radians(5)) @ -n
    place(w, target - n * 4.0, d, True, np.zeros(4))
    w.step(0.005)
    assert w.force == pytest.approx(k * 4.0 * math.cos(math.radians(5)), rel=1e-4)
    ev = run(w, STATION.cfg.patient.sample_time_s + 0.05)
    assert "s1 sampled" in ev and w.swab("s1").sampled
    assert w.swab("s1").peak_force == pytest.approx(k * 4.0, rel=1e-6)
    assert w.collisions == 0, w.last_collision


def test_bite_block_collision():
    w = world("patient")
    hold_swab(w)
    _, n = STATION.target()
    # Swab tip 30 mm deep but 20 mm to the side: the shaft crosses the bite block outside its opening.
    place(w, g.apply(STATION.patient, [30.0, 20.0, 0.0]), -n, True, np.zeros(4))
    w.step(0.005)
    assert w.collisions >= 1 and w.last_collision in ("bite_block", "oral_cavity")


def test_insertion_bottom_contact_and_break_off():
    w = world("tube_rack")
    hold_swab(w)
    up, rim = STATION.rack[:3, 2], STATION.tube_rims["t2"]
    depth_in = STATION.cfg.rack.inner_depth_mm
    place(w, rim - up * 60.0, -up, True)
    w.step(0.005)
    s = w.swab("s1")
    assert s.tube == "t2" and s.insertion == pytest.approx(60.0, abs=1e-6) and s.bend_deg < 0.01
    # Bent 30 deg at only 60 mm: the break point is still above the rim, nothing breaks.
    d = g.rot_axis(STATION.rack[:3, 1], math.radians(30)) @ -up
    place(w, rim + d * 60.0, d, True)
    w.step(0.005)
    assert not s.broken and s.tube == "t2" and s.bend_deg == pytest.approx(30.0, abs=0.01)
    # Down to 2 mm past the tube bottom: the bottom pushes back.
    place(w, rim - up * (depth_in + 2.0), -up, True)
    w.step(0.005)
    assert w.force == pytest.approx(STATION.cfg.rack.bottom_stiffness_n_per_mm * 2.0, rel=1e-6)
    assert w.contact == "tube_bottom" and not s.broken
    # 85 mm in (past the 80 mm break point) and bent 30 deg at the rim: it breaks.
    place(w, rim - up * 85.0, -up, True)
    w.step(0.005)
    place(w, rim + d * 85.0, d, True)
    ev = w.step(0.005)
    assert any("broke at the rim of t2" in e for e in ev), ev
    assert s.broken and s.head is not None and s.head.tube == "t2"
    assert s.length == pytest.approx(STATION.cfg.swab.length_mm - STATION.cfg.swab.breakpoint_mm)
    head = g.unflat(s.head.pose_world)
    # The head piece rests on the tube bottom.
    np.testing.assert_allclose(g.apply(head, [0, 0, s.head.length_mm]), rim - up * depth_in, atol=1e-6)
    assert w.held() is s  # the short handle part stays on the cup
    w.set_pneumatics(False, True)
    ev = run(w, 0.3)
    assert "released broken s1" in ev
    snap = w.snapshot(1, 0)
    truth = next(t for t in snap.swabs if t.id == "s1")
    assert truth.broken and truth.tube == "t2" and truth.status is SwabStatus.DROPPED


def test_release_into_a_tube():
    w = world("tube_rack")
    hold_swab(w, "s2")
    up, rim = STATION.rack[:3, 2], STATION.tube_rims["t1"]
    place(w, rim - up * 40.0, -up, True)
    w.step(0.005)
    w.set_pneumatics(False, True)
    ev = run(w, 0.3)
    assert "released s2 into tube t1" in ev
    s = w.swab("s2")
    assert s.status is SwabStatus.IN_TUBE and not s.broken
    np.testing.assert_allclose(s.tip(), rim - up * STATION.cfg.rack.inner_depth_mm, atol=1e-6)


def test_model_error_is_about_a_millimetre():
    """The simulated robot differs from the controller's model by 0.2..1.5 mm at the tip (paper sec. 4.1)."""
    truth = TrueRobot(MODEL, ModelError())
    poses = np.radians([
        [0, 0, 0, 0], [0, 45, 0, 45], [30, 0, -30, 0], [-40, 20, 40, -20], [20, 60, -10, 20],
        [60, -30, 20, 10], [-20, -50, 30, 40], [45, 45, 45, 45], [-60, 10, 0, 50],
    ])
    errs = []
    for a in poses:
        _, tip = truth.tip_from_cables(m.cable_lengths(MODEL, a))
        errs.append(float(np.linalg.norm(tip[:3, 3] - m.fk(MODEL, a)[:3, 3])))
    assert all(0.2 <= e <= 1.5 for e in errs), np.round(errs, 3)
    rng = np.random.default_rng(0)
    sample = []
    for a in rng.uniform(-0.6, 0.6, (200, 4)) * MODEL.limit:
        _, tip = truth.tip_from_cables(m.cable_lengths(MODEL, a))
        sample.append(float(np.linalg.norm(tip[:3, 3] - m.fk(MODEL, a)[:3, 3])))
    assert max(sample) <= 1.5 and 0.3 <= float(np.median(sample)) <= 1.0


def test_tubes_and_slots_are_consumed():
    """A second run finds a swab in the next slot and must use a free tube: a used one is blocked."""
    w = world("tube_rack")
    hold_swab(w, "s1")
    up = STATION.rack[:3, 2]
    rim = STATION.tube_rims["t2"]
    d = g.rot_axis(STATION.rack[:3, 1], math.radians(30)) @ -up
    place(w, rim - up * 85.0, -up, True)
    w.step(0.005)
    place(w, rim + d * 85.0, d, True)
    assert any("broke at the rim of t2" in e for e in w.step(0.005))
    w.set_pneumatics(False, True)
    run(w, 0.3)
    bp = STATION.cfg.swab.breakpoint_mm
    assert w.tube_free_depth("t2") == pytest.approx(STATION.cfg.rack.inner_depth_mm - bp)
    assert w.tube_free_depth("t3") == STATION.cfg.rack.inner_depth_mm
    # The next swab comes from the next slot: the others still stand in the holder.
    assert [s.status for s in w.swabs[1:]] == [SwabStatus.IN_HOLDER] * 3
    place(w, rim + up * 100.0, -up, False)  # away from the rack before the next swab is on the cup
    hold_swab(w, "s2")
    # Into the used tube: the head piece in it stops the new swab 80 mm early.
    place(w, rim - up * 20.0, -up, True)
    w.step(0.005)
    assert w.contact == "tube_bottom"
    assert w.force == pytest.approx(STATION.cfg.rack.bottom_stiffness_n_per_mm * (20.0 - (97.0 - bp)), rel=1e-6)
    # A free tube takes it to the sampling depth with no bottom contact.
    place(w, STATION.tube_rims["t3"] - up * 88.0, -up, True)
    w.step(0.005)
    assert w.swab("s2").tube == "t3" and w.contact != "tube_bottom" and abs(w.force) < 1e-9
    # A whole swab released into t3 fills it: nothing else goes in.
    w.set_pneumatics(False, True)
    assert "released s2 into tube t3" in run(w, 0.3)
    assert w.tube_free_depth("t3") == 0.0
