"""The moving patient's head motion (services/sim/patient.py): a pure function of (seed, t), within its bounds, at
its frequencies, with smooth jerks at the configured mean rate; the configuration's limits."""

from __future__ import annotations

import itertools
import math

import msgspec
import numpy as np
import pytest

from services.sim.patient import MotionParams, PatientMotion


def motion(**kw: object) -> PatientMotion:
    return PatientMotion(MotionParams(enabled=True, **kw))  # type: ignore[arg-type]


def test_a_pure_function_of_seed_and_time_in_any_order():
    times = np.random.default_rng(5).uniform(0.0, 3600.0, 400)
    ref = [motion(seed=7).offset(t).tobytes() for t in times]
    fresh, shuffled = motion(seed=7), np.random.default_rng(6).permutation(len(times))
    got = {int(i): fresh.offset(times[i]).tobytes() for i in shuffled}  # another instance, another order
    assert [got[i] for i in range(len(times))] == ref
    other = [motion(seed=8).offset(t).tobytes() for t in times]
    assert sum(a != b for a, b in zip(ref, other, strict=True)) == len(times)  # another patient moves otherwise


def test_each_part_within_its_bound_and_the_sine_reaches_its_amplitude():
    m = motion(seed=3, amplitude_mm=[5.0, 2.0, 0.5], drift_mm=2.0, jerk_mm=4.0, jerks_per_min=6.0)
    t = np.arange(0.0, 1800.0, 0.05)
    parts = np.array([np.concatenate(m.parts(x)) for x in t])  # (n, 9): sine, drift, jerk
    sine, drift, jerk = parts[:, :3], parts[:, 3:6], parts[:, 6:]
    assert np.all(np.abs(sine) <= np.array([5.0, 2.0, 0.5]) + 1e-12)
    np.testing.assert_allclose(np.abs(sine).max(axis=0), [5.0, 2.0, 0.5], rtol=2e-3)
    assert np.abs(drift).max() <= 2.0 and np.abs(drift).max() > 1.0  # bounded, and it does wander
    assert np.linalg.norm(jerk, axis=1).max() <= 4.0 + 1e-12
    offsets = sine + drift + jerk
    assert np.all(np.abs(offsets) <= m.bound_mm() + 1e-12)
    np.testing.assert_array_equal(offsets[::997], np.array([m.offset(x) for x in t[::997]]))


def test_the_sinusoids_frequencies_from_the_spectrum():
    # No drift, no jerks: each axis is one sine; its spectrum's peak is its drawn frequency, within [lo, hi].
    fs, n = 20.0, 20 * 400
    t = np.arange(n) / fs
    for freq, seed in (([0.1, 0.5], 11), ([0.3, 0.3], 12)):
        m = motion(seed=seed, frequency_hz=freq, drift_mm=0.0, jerk_mm=0.0, amplitude_mm=[5.0, 5.0, 5.0])
        x = np.array([m.offset(v) for v in t])
        spec = np.abs(np.fft.rfft(x * np.hanning(n)[:, None], axis=0))
        f = np.fft.rfftfreq(n, 1 / fs)
        peak = f[np.argmax(spec, axis=0)]
        drawn = m.omega / (2 * math.pi)
        assert np.all(drawn >= freq[0]) and np.all(drawn <= freq[1])
        np.testing.assert_allclose(peak, drawn, atol=1.0 / 400.0)  # the bin width
        # Nothing else: the energy outside +-0.02 Hz of the drawn frequency is under 1 % of the total.
        for ax in range(3):
            near = np.abs(f - drawn[ax]) < 0.02
            assert (spec[~near, ax] ** 2).sum() < 0.01 * (spec[:, ax] ** 2).sum()
    assert np.all(peak == pytest.approx(0.3, abs=1.0 / 400.0))


def test_the_drift_is_slow():
    m = motion(seed=4, amplitude_mm=[0.0, 0.0, 0.0], jerk_mm=0.0, drift_mm=3.0, drift_period_s=120.0)
    t = np.arange(0.0, 600.0, 0.5)
    v = np.array([m.velocity(x) for x in t])
    # Two sines with periods of 120 s and 194 s: at most 3 mm * 2 pi / 120 s = 0.16 mm/s.
    assert np.abs(v).max() <= 3.0 * 2 * math.pi / 120.0 + 1e-12


def test_velocity_is_the_offsets_derivative():
    m = motion(seed=9, jerks_per_min=6.0)
    h = 1e-5
    for t in np.random.default_rng(1).uniform(0.0, 600.0, 300):
        fd = (m.offset(t + h) - m.offset(t - h)) / (2 * h)
        np.testing.assert_allclose(m.velocity(t), fd, atol=2e-4)


def _jerks(m: PatientMotion, t_end: float) -> list:
    return [j for k in range(int(t_end / m.slot_s)) if (j := m.jerk(k)) is not None]


def test_jerks_are_smooth_moves_there_and_back_one_at_a_time():
    p = dict(seed=21, jerk_mm=3.0, jerks_per_min=4.0, jerk_rise_s=0.25, jerk_hold_s=0.5, jerk_return_s=1.5)
    m = motion(**p)
    js = _jerks(m, 3600.0)
    assert js
    dur = m.p.jerk_s()
    for a, b in itertools.pairwise(js):
        assert b.start_s >= a.start_s + dur  # never two at once
    for j in js[:20]:
        mag = float(np.linalg.norm(j.displacement_mm))
        assert 1.5 - 1e-9 <= mag <= 3.0 + 1e-9
        k = math.floor(j.start_s / m.slot_s)
        assert k * m.slot_s <= j.start_s and j.start_s + dur <= (k + 1) * m.slot_s  # inside its slot
        s0, t1 = j.start_s, j.start_s + 0.25
        assert m.jerk_shape(s0) == (0.0, 0.0)
        assert m.jerk_shape(t1) == (1.0, 0.0)  # there, at rest, after the rise
        assert m.jerk_shape(t1 + 0.25) == (1.0, 0.0)  # held
        assert m.jerk_shape(t1 + 0.5) == pytest.approx((1.0, 0.0), abs=1e-12)  # the return starts at rest
        assert m.jerk_shape(s0 + dur)[0] == 0.0 and abs(m.jerk_shape(s0 + dur - 1e-9)[1]) < 1e-6  # back, at rest
        # The rise is a minimum-jerk move: half way at half time, peak speed 15/8 of the mean.
        assert m.jerk_shape(s0 + 0.125) == pytest.approx((0.5, 1.875 / 0.25))
        # Continuous: no step anywhere (the largest change over 1 ms stays below the peak speed's).
        u = np.arange(s0 - 0.01, s0 + dur + 0.01, 0.001)
        f = np.array([m.jerk_shape(x)[0] for x in u])
        assert np.abs(np.diff(f)).max() <= 1.875 / 0.25 * 0.001 + 1e-9


def test_jerks_come_at_the_mean_rate():
    m = motion(seed=2, jerks_per_min=2.0)
    hours = 10.0
    n = len(_jerks(m, hours * 3600.0))
    slots = int(hours * 3600.0 / m.slot_s)
    mean, sd = slots * m.p_jerk, math.sqrt(slots * m.p_jerk * (1 - m.p_jerk))
    assert mean == pytest.approx(2.0 * 60 * hours, rel=0.01)
    assert abs(n - mean) < 4 * sd, (n, mean, sd)
    assert not _jerks(motion(seed=2, jerks_per_min=0.0), 3600.0)


def test_the_configuration_refuses_what_the_model_does_not_cover():
    def decode(**kw: object) -> MotionParams:
        return msgspec.convert(kw, MotionParams)

    for bad, what in (({"amplitude_mm": [5.5, 0.0, 0.0]}, "amplitude_mm"),
                      ({"frequency_hz": [0.05, 0.3]}, "frequency"), ({"frequency_hz": [0.4, 0.2]}, "low end"),
                      ({"jerks_per_min": 5.0, "jerk_return_s": 10.0}, "slot")):
        with pytest.raises(msgspec.ValidationError, match=what):
            decode(**bad)
    assert decode(amplitude_mm=[5.0, 5.0, 5.0], frequency_hz=[0.3, 0.3]).enabled is False  # off by default
