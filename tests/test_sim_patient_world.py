"""sim/world carries the moving patient: the patient frame, its marker and the throat target move with the world's
time (in process and from the simulator process over Zenoh); a still patient's sim/world is what it was."""

from __future__ import annotations

import re

import msgspec
import numpy as np
import pytest

from services.common.messages import decode, encode
from services.interfaces.sim import WorldState
from services.sim.loadcell import LoadCellParams
from services.sim.patient import MotionParams, PatientMotion, PatientParams
from services.sim.stage import StageParams
from services.sim.wall import WallParams
from services.sim.world import World

from .conftest import ROOT
from .test_sim_world import EXACT, MODEL, STATION, hold_swab, place
from .test_vision_sim_integration import Latest

MOTION = MotionParams(enabled=True, seed=17, amplitude_mm=[5.0, 4.0, 3.0], frequency_hz=[0.3, 0.3], jerks_per_min=6.0)


def _marker(mk_list: list, obj: str) -> np.ndarray:
    return np.reshape(next(mk.pose_world for mk in mk_list if mk.object == obj), (4, 4))


def test_the_snapshot_carries_the_moving_patient():
    w = World(STATION, MODEL, EXACT, StageParams(), "patient", patient=PatientParams(motion=MOTION),
              force_sensor=LoadCellParams(enabled=True, seed=1))
    ref = PatientMotion(MOTION)
    nominal = {mk.object: mk.pose for mk in STATION.markers}
    seen = []
    for _ in range(300):
        assert not w.at_fixed_point()  # a moving head is never still: every step runs
        w.step(0.01)
        snap = decode(encode(w.snapshot(1, 1)), WorldState)  # what goes on the wire, checked both ways
        pt = snap.patient
        assert pt is not None and pt.t_s == w.t_s
        d = ref.offset(pt.t_s)  # a pure function of (seed, t): the test's own instance gives the same floats
        assert pt.offset_mm == d.tolist()
        assert pt.velocity_mm_s == ref.velocity(pt.t_s).tolist()
        moved = nominal["patient"].copy()
        moved[:3, 3] += d
        np.testing.assert_array_equal(_marker(snap.markers, "patient"), moved)
        for other in ("swab_holder", "tube_rack"):
            np.testing.assert_array_equal(_marker(snap.markers, other), nominal[other])
        expect = STATION.patient.copy()
        expect[:3, 3] += d
        np.testing.assert_array_equal(np.reshape(pt.pose_world, (4, 4)), expect)
        np.testing.assert_allclose(pt.target_mm, STATION.target()[0] + d, atol=1e-9)
        assert snap.tool.sensor_force_n is not None and abs(snap.tool.sensor_force_n) <= 0.04  # bias + drift only
        seen.append(d)
    span = np.ptp(np.array(seen), axis=0)
    assert np.all(span > 2.0)  # 3 s at 0.3 Hz: most of a cycle on every axis
    assert w.t_s == pytest.approx(3.0)


def test_a_still_patient_leaves_sim_world_as_it_was():
    w = World(STATION, MODEL, EXACT, StageParams(), "patient")  # the defaults: off
    hold_swab(w)
    target, n = STATION.target()
    place(w, target - n * 2.0, -n, True, np.zeros(4))
    w.step(0.01)
    raw = msgspec.json.decode(msgspec.json.encode(w.snapshot(1, 1)))
    assert "patient" not in raw and "sensor_force_n" not in raw["tool"] and raw["last_collision"] is None
    assert raw["tool"]["force_n"] == pytest.approx(STATION.cfg.patient.stiffness_n_per_mm * 2.0)
    assert [mk["pose_world"] for mk in raw["markers"]] == [mk.pose.reshape(-1).tolist() for mk in STATION.markers]
    # The wall on (a still head): the patient truth appears with the contact, the force is the wall's law.
    walled = World(STATION, MODEL, EXACT, StageParams(), "patient",
                   patient=PatientParams(wall=WallParams(enabled=True, stiffness_n_per_mm=1.0)))
    hold_swab(walled)
    place(walled, target - n * 2.0, -n, True, np.zeros(4))
    walled.step(0.01)
    walled.step(0.01)
    snap = walled.snapshot(1, 1)
    assert snap.patient is not None and snap.patient.offset_mm == [0.0, 0.0, 0.0]
    assert snap.patient.penetration_mm == pytest.approx(2.0) and snap.tool.force_n == pytest.approx(2.0)


@pytest.mark.integration
def test_the_simulator_publishes_the_moving_patient(start_service, session, keys, tmp_path):
    cfg = tmp_path / "sim.toml"
    text = (ROOT / "configs/sim.toml").read_text()
    start, end = text.index("[sim.patient.motion]"), text.index("[sim.patient.wall]")
    section = re.sub(r"(?m)^enabled = false", "enabled = true", text[start:end])
    section = re.sub(r"(?m)^seed = 0", "seed = 17", section)
    section = re.sub(r"(?m)^amplitude_mm = \[[^]]*\]", "amplitude_mm = [5.0, 4.0, 3.0]", section)
    section = re.sub(r"(?m)^frequency_hz = \[[^]]*\]", "frequency_hz = [0.3, 0.3]", section)
    cfg.write_text(text[:start] + section + text[end:])
    world = Latest(session, keys.sim_world, WorldState)
    try:
        start_service("sim", cfg)
        first = world.wait(lambda x: x.patient is not None and x.patient.t_s > 0.2, 15.0, "a moving patient")
        n0 = world.count
        last = world.wait(lambda x: x.patient.t_s > first.patient.t_s + 1.0, 10.0, "a second of motion")
        ref = PatientMotion(msgspec.convert({**msgspec.to_builtins(MOTION), "jerks_per_min": 1.0}, MotionParams))
        nominal = next(mk.pose for mk in STATION.markers if mk.object == "patient")
        for snap in (first, last):
            d = ref.offset(snap.patient.t_s)
            assert snap.patient.offset_mm == d.tolist()
            moved = nominal.copy()
            moved[:3, 3] += d
            np.testing.assert_array_equal(_marker(snap.markers, "patient"), moved)
        assert np.linalg.norm(np.subtract(last.patient.offset_mm, first.patient.offset_mm)) > 0.5
        # A moving truth is never thinned to the rest rate (10 Hz): about 50 per second of world time.
        assert world.count - n0 >= 25, world.count - n0
    finally:
        world.sub.undeclare()
