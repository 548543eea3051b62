"""sim/world at rest (issue 14): what is sent when nothing changes, and that the cached parts of a step and a
snapshot are what a fresh computation gives."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim.snapshot import RestThinning, snapshot
from services.sim.world import World

from .test_sim_world import MODEL, STATION, place, world

RATE_HZ, PUBLISH_HZ, REST_HZ, REST_AFTER_S = 100.0, 50.0, 10.0, 1.0


def fresh(w: World):
    """The snapshot computed from scratch (no cached pose, seal or snapshot part)."""
    w._poses, w._seal = None, None
    w.snap_cache.clear()
    return snapshot(w, 1, 1)


def steps(w: World, th: RestThinning, k0: int, n: int) -> tuple[list[int], list]:
    """Step k0..k0+n-1 as the service does; the steps whose snapshot is sent, and those snapshots."""
    sent, snaps = [], []
    for k in range(k0, k0 + n):
        w.step(1.0 / RATE_HZ)
        if k % th.every == 0:
            snap = w.snapshot(k, 0)
            if th.due(k, snap) is not None:
                sent.append(k)
                snaps.append(snap)
    return sent, snaps


def test_a_still_world_is_sent_at_the_rest_rate_and_a_change_at_once():
    w = world("home")
    th = RestThinning(RATE_HZ, PUBLISH_HZ, REST_HZ, REST_AFTER_S)
    sent, _ = steps(w, th, 0, 300)
    # The first second at the full rate (every second step), then one in ten steps.
    assert sent[:50] == list(range(0, 100, 2))
    assert sent[50:] == list(range(100, 300, 10))
    # At rest a sample still names the newest motor state (same lengths, new stamp).
    w.set_cables(w.cables.copy(), stamp_ns=123, seq=7)
    sent, snaps = steps(w, th, 300, 10)
    assert sent == [300] and snaps[0].robot.motor_stamp_ns == 123 and snaps[0].robot.motor_seq == 7
    # The pump starts: the pressure changes, so the very next snapshot is sent, and every one after it.
    w.set_pneumatics(True, False)
    sent, snaps = steps(w, th, 311, 40)
    assert sent == list(range(312, 351, 2))
    assert snaps[0].tool.pump_on and snaps[0].tool.pressure_kpa < 0.0
    # A robot that moves: sent at once, at the full rate, for rest_after_s after it stopped.
    steps(w, th, 351, 1000)  # the pressure settles: at rest again
    place(w, w.cup_world()[:3, 3] + [0.0, 0.0, 5.0], w.cup_world()[:3, 2], False)
    sent, snaps = steps(w, th, 1351, 100)
    assert sent == list(range(1352, 1451, 2))
    assert not np.allclose(snaps[0].robot.tip_pose_world, fresh(world("home")).robot.tip_pose_world)


def test_a_vented_cup_settles_and_the_world_is_still_again():
    """The pressure reaches its target exactly (it does not creep through denormals for minutes), so a world
    after a run is sent at the rest rate again."""
    w = world("home")
    w.set_pneumatics(True, False)
    th = RestThinning(RATE_HZ, PUBLISH_HZ, REST_HZ, REST_AFTER_S)
    steps(w, th, 0, 100)
    assert w.pressure < -2.0
    w.set_pneumatics(False, True)
    sent, _ = steps(w, th, 100, 300)  # 3 s: settled within about 1 s, then 1 s at the full rate
    assert w.pressure == 0.0
    assert sent[-5:] == list(range(350, 400, 10))


def test_a_pressed_cup_keeps_the_full_rate_while_still():
    """Anything touching (the force is a safety input) is sent at the full rate, changed or not."""
    w = world("swab_holder")
    slot = STATION.slots[2]
    place(w, slot[:3, 3] + slot[:3, 2] * 1.0, slot[:3, 2], False)
    th = RestThinning(RATE_HZ, PUBLISH_HZ, REST_HZ, REST_AFTER_S)
    sent, snaps = steps(w, th, 0, 400)
    assert snaps[-1].tool.force_n > 0.0 and snaps[-1].tool.contact == "handle"
    assert sent == list(range(0, 400, 2))


@pytest.mark.parametrize("start", ["home", "swab_holder"])
def test_cached_parts_equal_a_fresh_computation(start: str):
    """Two worlds in lockstep, one with every cache dropped and no step skipped: the same physics, also across
    still stretches (where the world skips its steps as fixed points) ended by a change."""
    w, ref = world(start), world(start)
    slot = STATION.slots[1]

    def press(dz: float):
        return lambda x: place(x, slot[:3, 3] + slot[:3, 2] * dz, slot[:3, 2], False)

    def lift(x: World) -> None:
        x.stage.pos = x.stage.pos + np.array([0.0, 0.0, 1.0])  # a teleport, in place of a motion

    actions = [press(30.0), press(3.0), lift, press(1.0), lambda x: x.set_pneumatics(True, False), press(0.5),
               lift, lambda x: x.set_pneumatics(False, False), lambda x: x.set_pneumatics(False, True),
               press(40.0), lambda x: x.set_pneumatics(True, False), lambda x: x.set_pneumatics(False, True)]
    skipped = 0
    for i, act in enumerate(actions):
        act(w)
        act(ref)
        for _ in range(150):
            fixed = w._fixed is not None
            ev = w.step(0.01)
            skipped += fixed
            ref._poses, ref._seal, ref._fixed = None, None, None
            assert ref.step(0.01) == ev, i
            assert (w.force, w.contact, w.sealed, w.pressure) == (ref.force, ref.contact, ref.sealed, ref.pressure), i
            assert w.snapshot(1, 1) == fresh(ref), i
    assert w.swab("s2").status == ref.swab("s2").status
    assert skipped > 300  # the still stretches were skipped, not stepped
    assert MODEL is w.model


def test_the_sag_centroid_in_closed_form_is_the_backbone_polyline_mean():
    """TrueRobot sums each section's samples in closed form: the same centroid, droop and tip as the mean of
    `m.backbone(model, alpha, SAG_SAMPLES)` it replaces."""
    from services.robot_model import model as m
    from services.sim.truth import GRAVITY_BASE, SAG_SAMPLES, ModelError, TrueRobot
    from services.station import geometry as g

    robot = TrueRobot(MODEL, ModelError())
    rng = np.random.default_rng(3)
    configs = [*rng.uniform(-MODEL.limit, MODEL.limit, (300, 4)), np.zeros(4), MODEL.limit, -MODEL.limit,
               np.array([1e-12, -1e-12, 0.0, 1e-9])]
    for a in configs:
        pts, _ = m.backbone(MODEL, a, SAG_SAMPLES)
        np.testing.assert_allclose(robot.centroid(a), pts.mean(axis=0), atol=1e-11)
        moment = np.cross(pts.mean(axis=0), GRAVITY_BASE)
        R = g.rot_axis(moment, robot.err.sag_rad_per_m * float(np.linalg.norm(moment)) * 1e-3)
        T = m.fk(MODEL, a)
        np.testing.assert_allclose(robot.tip(a)[:3, 3], R @ T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(robot.tip(a)[:3, :3], R @ T[:3, :3], atol=1e-12)
