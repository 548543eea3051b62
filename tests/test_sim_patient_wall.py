"""The compliant pharyngeal wall (services/sim/wall.py) and the load cell (services/sim/loadcell.py): the force law
with its spring, damping and friction, on its own and in the world against a moving head; the sensor's bandwidth,
rate and bias."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.loadcell import LoadCell, LoadCellParams
from services.sim.patient import MotionParams, PatientParams
from services.sim.stage import StageParams
from services.sim.wall import Wall, WallParams
from services.sim.world import World

from .test_sim_world import EXACT, MODEL, STATION, hold_swab, place

N = np.array([-1.0, 0.0, 0.0])  # the wall's outward normal (toward the mouth)
P = np.array([1000.0, 0.0, 1150.0])
AXIS = -N  # the swab points into the throat
K, C, MU = 0.8, 0.05, 0.3


def wall(**kw: object) -> Wall:
    return Wall(WallParams(enabled=True, **{"stiffness_n_per_mm": K, "damping_n_s_per_mm": C, "friction": MU,
                                            **kw}), 0.3)  # type: ignore[arg-type]


def test_spring_alone_at_rest_and_clear_of_the_wall():
    w = wall()
    for pen in (-1.0, 0.0, 0.5, 2.0, 4.0):
        w.forget()
        for _ in range(3):
            c = w.contact(P - N * pen, AXIS, P, N, 0.01)
        assert c.penetration_mm == pytest.approx(pen) and c.rate_mm_s == 0.0
        assert c.normal_n == pytest.approx(max(0.0, K * pen)) and c.axial_n == pytest.approx(max(0.0, K * pen))
        assert np.all(c.friction_n == 0.0)
    assert Wall(WallParams(enabled=True), 0.3).k == 0.3  # unset: the station's stiffness
    first = wall()
    assert first.contact(P - N * 2.0, AXIS, P, N, 0.01).rate_mm_s == 0.0  # no history: no rate


def test_damping_on_the_penetration_rate_and_the_wall_never_pulls():
    w, dt = wall(), 0.01
    for v in (5.0, -5.0, -60.0):  # in, out slowly, out fast (the damper would pull: it does not)
        w.forget()
        w.contact(P - N * 2.0, AXIS, P, N, dt)
        c = w.contact(P - N * (2.0 + v * dt), AXIS, P, N, dt)
        assert c.rate_mm_s == pytest.approx(v)
        assert c.normal_n == pytest.approx(max(0.0, K * c.penetration_mm + C * v))
    assert c.normal_n == 0.0 and c.axial_n == 0.0


def test_a_head_moving_onto_a_still_swab_presses_as_a_swab_pushed_into_a_still_head():
    dt, v = 0.01, 4.0
    a, b = wall(), wall()
    for i in range(5):
        tip_moves = a.contact(P - N * (1.0 + v * dt * i), AXIS, P, N, dt)
        wall_moves = b.contact(P - N * 1.0, AXIS, P + N * v * dt * i, N, dt)
    assert wall_moves.normal_n == pytest.approx(tip_moves.normal_n) == pytest.approx(K * (1.0 + 4 * v * dt) + C * v)


def test_coulomb_friction_on_the_slip_regularised_below_the_stick_speed():
    dt = 0.01
    for slip_mm_s, scale in ((10.0, 1.0), (-3.0, 1.0), (0.25, 0.5)):  # stick_mm_s 0.5: viscous below it
        w = wall(stick_mm_s=0.5, damping_n_s_per_mm=0.0)
        w.contact(P - N * 2.0, AXIS, P, N, dt)
        c = w.contact(P - N * 2.0 + np.array([0.0, slip_mm_s * dt, 0.0]), AXIS, P, N, dt)
        fn = K * 2.0
        assert c.normal_n == pytest.approx(fn)
        np.testing.assert_allclose(c.friction_n, [0.0, -math.copysign(MU * fn * scale, slip_mm_s), 0.0])
    # A tilted swab whose tip slides the way it points: the load cell reads the normal push's share along the
    # shaft plus the friction's, which holds the tip back against the slip (more compression).
    tilt = math.radians(20.0)
    axis = np.array([math.cos(tilt), math.sin(tilt), 0.0])
    w = wall(damping_n_s_per_mm=0.0)
    w.contact(P - N * 2.0, axis, P, N, dt)
    c = w.contact(P - N * 2.0 + np.array([0.0, 5.0 * dt, 0.0]), axis, P, N, dt)
    fn = K * 2.0
    assert c.axial_n == pytest.approx(fn * math.cos(tilt) + MU * fn * math.sin(tilt))


def _moving_world(**motion: object) -> World:
    pp = PatientParams(motion=MotionParams(enabled=True, seed=5, **motion),  # type: ignore[arg-type]
                       wall=WallParams(enabled=True, stiffness_n_per_mm=K, damping_n_s_per_mm=C, friction=MU))
    return World(STATION, MODEL, EXACT, StageParams(), "patient", patient=pp)


def test_the_moving_head_against_a_held_swab_in_the_world():
    # 3 mm along x (toward and away from the robot) at 0.3 Hz, nothing else: the wall comes and goes on a swab
    # held 1.5 mm into the nominal wall, and the force follows the law of the head's offset and velocity.
    w = _moving_world(amplitude_mm=[3.0, 0.0, 0.0], frequency_hz=[0.3, 0.3], drift_mm=0.0, jerk_mm=0.0)
    hold_swab(w)
    target, n = STATION.target()
    place(w, target - n * 1.5, -n, True, np.zeros(4))
    dt, forces, laws = 0.01, [], []
    for _ in range(800):
        w.step(dt)
        pen = 1.5 - float(w.patient.offset[0])  # the head moving toward the robot (-x) presses harder
        law = K * pen + C * -float(w.patient.velocity[0]) if pen > 0 else 0.0
        forces.append(w.force)
        laws.append(max(0.0, law))
        assert w.patient.target[0] == pytest.approx(target + w.patient.offset)
    f, law = np.array(forces[5:]), np.array(laws[5:])
    # The rate is the step's finite difference: within the analytic velocity's change over one step.
    np.testing.assert_allclose(f, law, atol=C * 3.0 * (2 * math.pi * 0.3) ** 2 * dt + 1e-6)
    assert f.max() == pytest.approx(K * 4.5, rel=0.05) and f.min() == 0.0  # pressed to 4.5 mm, and released
    assert 0.55 < (f > 0).mean() < 0.75  # touching while 3 sin < 1.5: two thirds of a cycle
    snap = w.snapshot(1, 1)
    assert snap.patient is not None and snap.patient.wall_friction_n == 0.0  # no slip: the head moves along x
    assert snap.patient.wall_normal_n == pytest.approx(f[-1], abs=1e-9)


def test_the_load_cell_lags_samples_and_carries_its_bias():
    p = LoadCellParams(enabled=True, seed=3, bias_n=0.05, drift_n=0.0, rate_hz=50.0, bandwidth_hz=10.0)
    cell, dt, t = LoadCell(p), 0.001, 0.0
    assert abs(cell.bias0) <= 0.05 and cell.bias0 != 0.0
    readings = []
    for _ in range(1000):  # a 1 N step at t = 0, 1 s at 1 kHz physics
        t += dt
        cell.step(t, dt, 1.0)
        readings.append(cell.reading)
    r = np.array(readings)
    # Sample-and-hold at 50 Hz: 51 samples (t = 0 and every 20 ms), the reading changes only on that grid.
    changed = np.flatnonzero(np.diff(r) != 0.0) + 1
    assert cell.samples == 51 and len(changed) >= 20 and np.all((changed + 1) % 20 == 0)
    tau = 1.0 / (2 * math.pi * 10.0)
    k = round(0.1 / dt) - 1  # t = 0.1 s is on the 50 Hz grid
    assert r[k] == pytest.approx(1.0 - math.exp(-0.1 / tau) + cell.bias0, abs=1e-9)
    assert r[-1] == pytest.approx(1.0 + cell.bias0, abs=1e-6)
    again = LoadCell(p)
    assert again.bias0 == cell.bias0 and LoadCell(LoadCellParams(enabled=True, seed=4)).bias0 != cell.bias0
    drifting = LoadCell(LoadCellParams(enabled=True, bias_n=0.0, drift_n=0.02, drift_period_s=60.0))
    b = [drifting.bias(x) for x in np.arange(0.0, 120.0, 0.5)]
    assert max(b) == pytest.approx(0.02, abs=1e-4) and min(b) == pytest.approx(-0.02, abs=1e-4)
