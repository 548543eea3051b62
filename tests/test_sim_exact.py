"""The simulator's shortcuts give the same floats as the expressions they replace (contacts.angle, the centroid)."""

from __future__ import annotations

import math

import numpy as np

from services.robot_model import model as m
from services.sim.contacts import angle
from services.sim.truth import SAG_SAMPLES, ModelError, TrueRobot
from services.station import geometry as g

from .test_sim_world import MODEL


def test_angle_is_geometry_angle_between_bit_for_bit():
    rng = np.random.default_rng(9)
    for i in range(20000):
        u = rng.normal(size=3) * rng.uniform(1e-3, 1e3)
        v = u * rng.uniform(-2, 2) + rng.normal(size=3) * (1e-9 if i % 5 == 0 else 1.0)  # near 0 / pi too
        if i % 11 == 0:
            v = -u.copy()
        got, ref = angle(u, v), g.angle_between(u, v)
        assert got == ref or (math.isnan(got) and math.isnan(ref)), (i, got, ref)
        z = u / np.linalg.norm(u)
        assert angle(z, -z) == g.angle_between(z, -z)


def _centroid_as_written(robot: TrueRobot, alpha: np.ndarray) -> np.ndarray:
    """The centroid's expression before its constants were kept (t and t * S computed every call)."""
    mdl, a = robot.model, np.asarray(alpha, dtype=np.float64)
    frames = m.section_frames(mdl, a)
    t = np.arange(1, SAG_SAMPLES + 1) / SAG_SAMPLES
    phi = t[None, :] * a[:, None]
    su = (t[None, :] * mdl.S[:, None] * m.g1(phi)).sum(axis=1)
    sw = (t[None, :] * mdl.S[:, None] * m.g2(phi)).sum(axis=1)
    total, base = np.zeros(3), np.eye(4)
    for i in range(len(mdl.S)):
        ct, st = math.cos(mdl.theta[i]), math.sin(mdl.theta[i])
        total += base[:3, :3] @ np.array([ct * su[i], st * su[i], sw[i]]) + SAG_SAMPLES * base[:3, 3]
        base = frames[i]
        total += base[:3, 3]
    return total / (1 + len(mdl.S) * (SAG_SAMPLES + 1))


def test_centroid_is_the_expression_it_replaces_bit_for_bit():
    robot, rng = TrueRobot(MODEL, ModelError()), np.random.default_rng(3)
    for i in range(3000):
        a = rng.uniform(-1.0, 1.0, 4) * MODEL.limit
        if i % 7 == 0:
            a[rng.integers(0, 4)] = 0.0
        assert robot.centroid(a).tobytes() == _centroid_as_written(robot, a).tobytes(), i


def test_section_frames_bit_for_bit_and_refusals_as_the_model():
    import pytest

    from services.sim.frames import SectionFrames

    frames, rng = SectionFrames(MODEL), np.random.default_rng(21)
    for i in range(6000):
        a = rng.uniform(-1.0, 1.0, 4) * MODEL.limit * (1.0 if i % 2 else 0.1)
        if i % 5 == 0:
            a[rng.integers(0, 4)] = 0.0  # a straight section: np.sinc's 0/0 stand-in
        if i % 13 == 0:
            a[rng.integers(0, 4)] = -0.0
        got, ref = frames(a), m.section_frames(MODEL, a)
        assert [f.tobytes() for f in got] == [f.tobytes() for f in ref], i
    for bad in ([np.nan, 0, 0, 0], [0, 0, 0, 10.0], [0.0] * 3):
        with pytest.raises(ValueError) as want:
            m.section_frames(MODEL, bad)
        with pytest.raises(ValueError, match=str(want.value)[:30].replace("(", r"\(").replace(")", r"\)")):
            frames(bad)
