"""The mouth estimator (services/task/mouthmotion.py), alone and in the force loop (tests/mouth_rig.py)."""

from __future__ import annotations

import math
import tomllib

import msgspec
import numpy as np
import pytest

from services.task.mouthmotion import MouthMotion, MouthTracking
from services.task.procedure import ProcedureConfig
from services.vision.tracking import ConstantVelocity

from .mouth_rig import Head, Loop, stats

NS = 1_000_000_000
FRAME_NS = round(NS / 30)
FLINCHES = [(6.0, (-3.0, 0.0, 0.0), 0.25), (12.0, (0.0, 3.0, -2.0), 0.25), (16.0, (2.0, 0.0, 0.0), 0.4)]


def _config() -> ProcedureConfig:
    with open("configs/procedure.toml", "rb") as f:
        return msgspec.convert(tomllib.load(f), ProcedureConfig)


def test_no_estimate_before_min_updates_nor_when_stale() -> None:
    cfg = MouthTracking()
    mm = MouthMotion(cfg)
    assert mm.estimate(0) is None
    for k in range(cfg.min_updates):
        assert mm.estimate(k * FRAME_NS) is None
        assert mm.update(k * FRAME_NS, (1.0, 2.0, 3.0))
    last = (cfg.min_updates - 1) * FRAME_NS
    est = mm.estimate(last)
    assert est is not None and est[0] == pytest.approx((1.0, 2.0, 3.0), abs=1e-6)
    assert mm.estimate(last + round(cfg.max_age_s * NS) + 1) is None  # stale
    assert not mm.update(last, (9.0, 9.0, 9.0))  # not after the last: ignored
    assert not mm.update(last + FRAME_NS, (math.nan, 0.0, 0.0))
    mm.reset()
    assert mm.estimate(last + FRAME_NS) is None


def test_follows_a_ramp_exactly_and_extrapolates_at_most_max_predict_s() -> None:
    """Noise-free constant velocity: the estimate at any later time is on the ramp, velocity exact; past
    max_predict_s it holds where the extrapolation stopped."""
    cfg = MouthTracking()
    mm = MouthMotion(cfg)
    v = np.array([10.0, -5.0, 2.0])
    for k in range(60):
        mm.update(k * FRAME_NS, tuple(v * k / 30))
    t_last = 59 / 30
    pos, vel = mm.estimate(round((t_last + 0.1) * NS))  # type: ignore[misc]
    assert np.allclose(vel, v, atol=0.05) and np.allclose(pos, v * (t_last + 0.1), atol=0.01)
    pos2, _ = mm.estimate(round((t_last + 0.25) * NS))  # type: ignore[misc]
    assert np.allclose(pos2, v * (t_last + cfg.max_predict_s), atol=0.02)


def test_outlier_gate_and_restart() -> None:
    """One wild position is rejected (the estimate does not move); `reacquire` agreeing ones restart there."""
    cfg = MouthTracking()
    mm = MouthMotion(cfg)
    for k in range(30):
        mm.update(k * FRAME_NS, (0.0, 0.0, 0.0))
    assert not mm.update(30 * FRAME_NS, (20.0, 0.0, 0.0))
    assert mm.rejected == 1 and mm.estimate(30 * FRAME_NS)[0][0] == pytest.approx(0.0, abs=1e-9)  # type: ignore[index]
    assert mm.update(31 * FRAME_NS, (0.1, 0.0, 0.0))  # back on the track: the pending rejection is forgotten
    for k in range(32, 32 + cfg.reacquire):
        assert not mm.update(k * FRAME_NS, (20.0, 0.0, 0.0))
    assert mm.restarts == 1 and mm.updates == 1
    for k in range(32 + cfg.reacquire, 40):
        mm.update(k * FRAME_NS, (20.0, 0.0, 0.0))
    assert mm.estimate(39 * FRAME_NS)[0][0] == pytest.approx(20.0, abs=1e-6)  # type: ignore[index]


def test_deterministic() -> None:
    rng = np.random.default_rng(5)
    zs = [tuple(rng.normal(0, 1, 3)) for _ in range(100)]
    outs = []
    for _ in range(2):
        mm = MouthMotion(MouthTracking())
        outs.append([(mm.update(k * FRAME_NS, z), mm.estimate(k * FRAME_NS + 7_000_000)) for k, z in enumerate(zs)])
    assert outs[0] == outs[1]


def test_config_section() -> None:
    tr = _config().sample.tracking
    assert tr == MouthTracking() or tr.jerk_psd_mm2_s5 > 0
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"jerk_psd_mm2_s5": -1.0}, MouthTracking)


def _open_loop(seed: int, source: str) -> tuple[float, float, float]:
    """The head 5 mm at 0.3 Hz on every axis, 30 Hz detections with 0.3 mm noise, the tool head's filter,
    40-70 ms to the task: MouthMotion's velocity and position error at the task's cycle (50 Hz), against the
    tool head's own velocity at its publish time (RMS, axis 0, after 2 s)."""
    rng = np.random.default_rng(seed)
    head = Head(phase_rad=(seed, 2.0 * seed, 3.0 * seed))
    mm = MouthMotion(_config().sample.tracking)
    kf: ConstantVelocity | None = None
    ev, ep, tv = [], [], []
    for i in range(600):
        t = i / 30
        z = head.pos(t) + rng.normal(0, 0.3, 3)
        if kf is None:
            kf = ConstantVelocity(z, 0.3, 200.0, 20.0)
        else:
            kf.update(z, 1 / 30)
        lat = rng.uniform(0.04, 0.07)
        x, _ = kf.predicted(lat)
        mm.update(round(t * NS), tuple(z if source == "raw" else x[:, 0] - x[:, 1] * lat))
        t_cycle = t + lat + rng.uniform(0.0, 0.02)
        est = mm.estimate(round(t_cycle * NS))
        if est is not None and t > 2.0:
            ev.append(est[1][0] - head.vel(t_cycle)[0])
            ep.append(est[0][0] - head.pos(t_cycle)[0])
            tv.append(x[0, 1] - head.vel(t + lat)[0])
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    return rms(ev), rms(ep), rms(tv)


@pytest.mark.parametrize("source", ["track", "raw"])
def test_velocity_is_smoother_than_the_tool_heads_track(source: str) -> None:
    """Measured: velocity RMS error 1.9-2.1 mm/s (the tool head's own velocity: 2.6 mm/s, at its publish
    time, i.e. 0-20 ms fresher); position 0.25-0.3 mm. Not the 0.5 mm/s a stiff wall's feed-forward needs:
    at 0.3 mm / 30 Hz / 40-70 ms a constant-acceleration model cannot have both (docs/task-machine.md)."""
    for seed in (1, 2, 3):
        v, p, track_v = _open_loop(seed, source)
        assert v < 0.9 * track_v and v < 2.4 and p < 0.35, (v, p, track_v)


def _loop(k: float, seed: int, estimator: str, flinch: bool = False, design: float | None = None,
          **plant: object) -> dict[str, float]:
    cfg = _config()
    fc = cfg.sample.force_control
    if design is not None:  # fixed gains for a stiffer wall than the population's (the stress sweep)
        fc = msgspec.structs.replace(fc, design_stiffness_n_per_mm=design, min_stiffness_n_per_mm=design)
    head = Head(flinches=FLINCHES if flinch else [], phase_rad=(seed, 2.0 * seed, 3.0 * seed))
    loop = Loop(head, stiffness_n_per_mm=k, seed=seed, estimator=estimator, lead_s=0.0, servo_velocity="mouth",
                **plant)  # type: ignore[arg-type]
    return stats(loop.run(fc, cfg.sample.tracking))


def test_soft_wall_held_with_the_estimated_mouth() -> None:
    """0.3 N/mm, the head 5 mm at 0.3 Hz on every axis, the mouth from the modelled track through MouthMotion,
    the stage as the sim builds it: contact within 4 s, no retract, never at the limit; measured 96-100 % in
    the window, RMS 0.23-0.24 N, peak 1.17-1.27 N (stiffer walls: docs/task-machine.md, not held)."""
    for seed in (1, 2, 3):
        s = _loop(0.3, seed, "mouthmotion")
        assert s["t_contact"] < 4.0 and not s["retract"] and s["regulated_s"] > 14.0, s
        assert s["in_window"] >= 0.85 and s["rms"] <= 0.4 and s["peak"] < 1.6, s


@pytest.mark.parametrize("k", [0.3, 1.0, 3.0])
def test_the_law_holds_every_wall_given_the_mouths_true_velocity(k: float) -> None:
    """The regulator with the true mouth velocity, the same plant: the targets at 0.3-3 N/mm (measured
    100 % in the window, RMS 0.06-0.09 N, peak 0.80-1.24 N). What is missing is the velocity, not the law.
    3 N/mm is above the population's design stiffness (1 N/mm): held with gains designed for it; with the
    default gains (too high for it) it retracts, and the retract's back-off keeps it below the limit."""
    for seed in (1, 2):
        s = _loop(k, seed, "ideal", design=3.0 if k > 1.0 else None)
        assert not s["retract"] and s["in_window"] >= 0.95 and s["rms"] <= 0.2 and s["peak"] < 1.5, s
        if k > 1.0:
            assert _loop(k, seed, "ideal")["peak"] < 2.0


@pytest.mark.parametrize("k", [0.1, 0.3, 1.0])
def test_no_track_at_depth_scheduled_gains_and_a_safe_retract(k: float) -> None:
    """The stack's case: the tip camera has lost the marker, so no feed-forward; the head moves 5 mm at 0.3 Hz
    on every axis (9.4 mm/s along the axis). Gains on the fit's upper bound in [0.5, 1] N/mm with a second
    integrator: measured (seeds 1-6) 0.1 N/mm 99-100 % in the window, RMS 0.24-0.27 N, peak <= 1.28 N;
    0.3 N/mm 57-98 %, RMS 0.31-0.54 N, one seed of six retracts (a predicted force on the fit's high
    stiffness); 1 N/mm mostly retracts (the stage's delay: ~60 ms at 9.4 mm/s is 0.6 N there). Every retract
    backs off at once (18 mm at 30 mm/s): the true force never reaches the 2 N limit."""
    for seed in (1, 2, 3):
        s = _loop(k, seed, "none")
        assert s["peak"] < 2.0, s
        if k <= 0.1:
            assert not s["retract"] and s["in_window"] >= 0.95 and s["rms"] <= 0.3, s
