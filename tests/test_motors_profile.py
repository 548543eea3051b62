"""Properties of the synchronised profiles, stop ramps and trajectory checks (pure, no bus)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.motors import profile as prof

N = 8
steps = st.integers(min_value=-20_000, max_value=20_000)
vec = st.lists(steps, min_size=N, max_size=N)
vlim = st.lists(st.floats(min_value=50.0, max_value=5_000.0), min_size=N, max_size=N)
alim = st.lists(st.floats(min_value=500.0, max_value=100_000.0), min_size=N, max_size=N)
jlim = st.lists(st.floats(min_value=1e4, max_value=1e7), min_size=N, max_size=N)
TOL = 1e-6


def _dense(p: prof.SyncProfile, n: int = 4001) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = np.linspace(0.0, p.T, n)
    x, v, a = p.sample(t)
    return t, x, v, a


@settings(max_examples=150, deadline=None)
@given(vec, vec, vlim, alim, jlim, st.booleans(), st.none() | st.floats(min_value=1.0, max_value=4.0))
def test_sync_profile_arrives_together_within_limits(start, target, vm, am, jm, scurve, stretch):
    vm, am, jm = np.array(vm), np.array(am), np.array(jm)
    fastest = prof.plan_sync(start, target, vm, am, jm, scurve)
    duration = None if stretch is None else fastest.T * stretch
    p = prof.plan_sync(start, target, vm, am, jm, scurve, duration)
    if duration is not None:
        assert pytest.approx(duration) == p.T
        assert p.T >= fastest.T * (1 - 1e-9)
    D = np.array(target, float) - np.array(start, float)
    moving = np.abs(D) > 0
    t, x, v, a = _dense(p)
    # Everyone starts at the start, everyone is at the target at T ...
    np.testing.assert_allclose(x[0], start, atol=1e-9)
    np.testing.assert_allclose(x[-1], target, atol=1e-6 * (1 + np.abs(D).max()))
    if p.T > 0 and moving.any():
        # ... and no moving motor gets there earlier: every motor's fraction of its own travel is the same
        # at every instant, and it rises strictly until T, so they all arrive together, at T.
        frac = (x[:, moving] - np.array(start, float)[moving]) / D[moving]
        np.testing.assert_allclose(frac, frac[:, :1].repeat(frac.shape[1], axis=1), atol=1e-9)
        speed = np.abs(v[1:-1, moving])
        assert (speed > 0).all()
        assert (np.diff(frac[:, 0]) >= -1e-12).all()
    # Velocity, acceleration (and jerk for the S-curve) within every motor's limits.
    assert (np.abs(v) <= vm * (1 + TOL) + 1e-9).all()
    assert (np.abs(a) <= am * (1 + TOL) + 1e-9).all()
    pv, pa, pj = p.peaks()
    assert (pv <= vm * (1 + TOL)).all() and (pa <= am * (1 + TOL)).all()
    if scurve:
        assert (pj <= jm * (1 + TOL)).all()
        if p.T > 0:
            jerk = np.diff(a, axis=0) / np.diff(t)[:, None]
            assert (np.abs(jerk) <= jm * 1.01 + 1e-6).all()
    # Position stays between start and target (so within any box both lie in).
    lo = np.minimum(start, target) - 1e-9
    hi = np.maximum(start, target) + 1e-9
    assert ((x >= lo) & (x <= hi)).all()


@settings(max_examples=100, deadline=None)
@given(vec, vec, vlim, alim, st.booleans(), st.sampled_from([100.0, 500.0]))
def test_rounded_per_cycle_commands_stay_within_one_step_of_the_limits(start, target, vm, am, scurve, hz):
    vm, am = np.array(vm), np.array(am)
    p = prof.plan_sync(start, target, vm, am, None if not scurve else vm * 1e4, scurve)
    dt = 1.0 / hz
    t = np.arange(0.0, p.T + dt, dt)
    cmd = np.round(p.sample(t)[0])
    cmd[-1] = target
    step = np.abs(np.diff(cmd, axis=0))
    assert (step <= np.ceil(vm * dt) + 1).all()


def test_too_short_duration_is_refused_naming_the_motor():
    with pytest.raises(prof.ProfileError, match="too short"):
        prof.plan_sync([0, 0], [1000, 10], [1000, 1000], [1e4, 1e4], duration=0.5, names=["m1", "m2"])
    p = prof.plan_sync([0, 0], [0, 0], [1, 1], [1, 1])
    assert p.T == 0.0
    np.testing.assert_array_equal(p.sample(0.3)[0], [0, 0])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(min_value=-5000, max_value=5000).map(lambda v: 0.0 if abs(v) < 1e-6 else v),
                min_size=N, max_size=N), alim)
def test_decel_reaches_rest_within_the_acceleration_limit(v0, am):
    v0, am = np.array(v0), np.array(am)
    d = prof.Decel.plan(np.zeros(N), v0, am)
    t = np.linspace(0.0, d.T, 501)
    v = np.array([d.sample(float(k))[1] for k in t])
    np.testing.assert_allclose(v[0], v0, atol=1e-9)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-9)
    if d.T > 0:
        acc = np.abs(np.diff(v, axis=0)) / np.diff(t)[:, None]
        assert (acc <= am * (1 + 1e-6)).all()
        # Synchronised: every motor's velocity is the same fraction of its start velocity.
        frac = v[250] / np.where(v0 == 0, 1.0, v0)
        np.testing.assert_allclose(frac[v0 != 0], frac[v0 != 0][0])


def test_check_track_accepts_a_sampled_profile_and_refuses_too_fast_ones():
    vm, am = np.full(2, 1000.0), np.full(2, 10_000.0)
    p = prof.plan_sync([0, 0], [800, -300], vm, am)
    t = np.linspace(0.0, p.T, int(np.ceil(p.T / 0.02)) + 1)
    x = p.sample(t)[0]
    names, mps = ["a", "b"], np.ones(2)
    prof.check_track(t, x, vm, am, 0.02, names, mps)
    with pytest.raises(prof.ProfileError, match="would move at"):
        prof.check_track(t, x * 2, vm, am, 0.02, names, mps)
    with pytest.raises(prof.ProfileError, match="accelerate"):
        prof.check_track(np.array([0.0, 0.1, 0.2]), np.array([[0, 0], [90, 0], [0, 0]]), vm, am, 0.0, names, mps)
    with pytest.raises(prof.ProfileError, match="increase"):
        prof.check_track(np.array([0.0, 0.1, 0.1]), np.zeros((3, 2)), vm, am, 0.0, names, mps)
    tr = prof.Track(t, x)
    np.testing.assert_allclose(tr.sample(p.T / 2), p.sample(p.T / 2)[0], atol=5.0)
    np.testing.assert_allclose(tr.sample(p.T + 1), [800, -300])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(min_value=-2000, max_value=2000).map(lambda v: 0.0 if abs(v) < 1e-6 else v),
                min_size=N, max_size=N), st.floats(min_value=-1.0, max_value=1.0), alim, jlim)
def test_jerk_limited_stop_keeps_the_shape_and_every_limit(v0, accel, am, jm):
    """The stop ramp (Ruckig's velocity interface on the common speed factor) from a moving, accelerating
    state: velocities keep their ratios (the arm's shape), every motor within its acceleration and jerk."""
    v0, am, jm = np.array(v0), np.array(am), np.array(jm)
    # The motion was accelerating (or decelerating) along its direction, within every limit.
    k = accel * float(np.min(am / np.where(v0 == 0, np.inf, np.abs(v0)), initial=1e9))
    d = prof.Decel.plan(np.zeros(N), v0, am, jm, a0=k * v0)
    t = np.linspace(0.0, d.T, 2001)
    x, v = (np.array(z) for z in zip(*(d.sample(float(s)) for s in t), strict=True))
    np.testing.assert_allclose(v[0], v0, atol=1e-9)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(x[-1], d.target, atol=1e-9)
    if d.T > 0:
        h = np.diff(t)[:, None]
        acc = np.diff(v, axis=0) / h
        assert (np.abs(acc) <= am * (1 + 1e-6) + 1e-9).all()
        jerk = np.diff(acc, axis=0) / h[1:]
        assert (np.abs(jerk) <= jm * 1.02 + 1e-6).all()
        frac = v / np.where(v0 == 0, 1.0, v0)
        moving = v0 != 0
        np.testing.assert_allclose(frac[:, moving], frac[:, moving][:, :1].repeat(moving.sum(), axis=1), atol=1e-9)
        # It only slows down: never faster than at the start, and never reversing.
        assert (np.abs(v) <= np.abs(v0) * (1 + 1e-9) + 1e-9).all()
        assert (frac[:, moving] >= -1e-9).all()


def test_the_stop_from_full_speed_takes_the_jerk_limited_time():
    # 40 mm/s = 2037 steps/s, 400 mm/s^2, 20000 mm/s^3 (configs/motors.toml): v/a + a/j = 0.1 + 0.02 s.
    mps = 2 * np.pi * 10 / 3200
    d = prof.Decel.plan(np.zeros(2), [40 / mps, -40 / mps], np.full(2, 400 / mps), np.full(2, 20_000 / mps))
    assert pytest.approx(0.12, abs=1e-6) == d.T
    slow = prof.Decel.plan(np.zeros(1), [4 / mps], np.full(1, 400 / mps), np.full(1, 20_000 / mps))
    assert pytest.approx(2 * np.sqrt(4 / 20_000), abs=1e-6) == slow.T  # below full acceleration: 28 ms


def test_a_move_with_a_duration_lasts_exactly_that_and_refuses_shorter():
    vm, am, jm = np.full(2, 1000.0), np.full(2, 10_000.0), np.full(2, 1e6)
    fastest = prof.plan_sync([0, 0], [800, -300], vm, am, jm, scurve=True)
    p = prof.plan_sync([0, 0], [800, -300], vm, am, jm, scurve=True, duration=2 * fastest.T)
    assert pytest.approx(2 * fastest.T) == p.T
    np.testing.assert_allclose(p.sample(p.T)[0], [800, -300])
    with pytest.raises(prof.ProfileError, match=r"too short.*motor 0 travels 800 steps"):
        prof.plan_sync([0, 0], [800, -300], vm, am, jm, scurve=True, duration=0.5 * fastest.T)
    with pytest.raises(prof.ProfileError, match="finite"):
        prof.plan_sync([0, 0], [np.nan, 0], vm, am, jm, scurve=True)
