"""The force regulator (services/task/forcectl.py) in a closed loop at 50 Hz against a compliant wall that moves."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import msgspec
import numpy as np
import pytest

from services.task.forcectl import Command, Decision, ForceControl, ForceRegulator, Reading
from services.task.procedure import ProcedureConfig

NS = 1_000_000_000
SUB = 20  # plant substeps per 50 Hz cycle (1 ms)


@dataclass
class Wall:
    """The posterior pharyngeal wall along the mouth axis (mm, + away from the robot), moving with the head:
    a sinusoid, a slow drift and smooth (minimum-jerk) jerks; penalty force with damping."""

    stiffness_n_per_mm: float = 1.0
    damping_n_s_per_mm: float = 0.005
    rest_mm: float = 10.0
    amp_mm: float = 5.0
    freq_hz: float = 0.3
    phase_rad: float = 0.0
    drift_mm_s: float = 0.05
    jerks: list[tuple[float, float, float]] = field(default_factory=list)  # (start s, mm, duration s)

    def pos(self, t: float) -> float:
        x = self.rest_mm + self.amp_mm * math.sin(2 * math.pi * self.freq_hz * t + self.phase_rad)
        x += self.drift_mm_s * t
        for t0, mm, dur in self.jerks:
            u = min(1.0, max(0.0, (t - t0) / dur))
            x += mm * (10 * u**3 - 15 * u**4 + 6 * u**5)
        return x

    def vel(self, t: float, h: float = 1e-4) -> float:
        return (self.pos(t + h) - self.pos(t - h)) / (2 * h)

    def force(self, tip_mm: float, tip_mm_s: float, t: float) -> float:
        pen = tip_mm - self.pos(t)
        if pen <= 0.0:
            return 0.0
        return max(0.0, self.stiffness_n_per_mm * pen + self.damping_n_s_per_mm * (tip_mm_s - self.vel(t)))


@dataclass
class Rig:
    """The plant around the regulator: the stage takes each command one cycle later and follows it with a
    first-order lag; the force sensor samples at 50 Hz with noise and reaches the controller `latency_s` late
    (stamped at its measurement); the tracker ("ideal") gives the mouth velocity `track_lag_s` late with
    white noise every other cycle: what the regulator needs from the track (docs/task-machine.md)."""

    wall: Wall
    noise_n: float = 0.03
    latency_s: float = 0.03
    stage_tau_s: float = 0.01
    track_lag_s: float = 0.01
    track_noise_mm_s: float = 0.5
    # tracker = "ab": the tip camera's track instead (docs/toolhead.md): 30 Hz exposures of the wall position
    # with camera_noise_mm, a steady-state alpha-beta filter (0.53, 0.20), published camera_latency_s after the
    # exposure, predicted to then; the controller takes the newest published velocity.
    tracker: str = "ideal"
    camera_noise_mm: float = 0.3
    camera_latency_s: float = 0.025
    ab_gains: tuple[float, float] = (0.53, 0.20)
    seed: int = 0
    duration_s: float = 20.0
    step_at_s: float | None = None  # a force step while in contact, to test the limit
    step_n: float = 0.0

    def run(self, cfg: ForceControl, limit_n: float = 2.0) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(self.seed)
        rate = cfg.rate_hz
        dt = 1.0 / rate
        t0 = 1 * NS
        reg = ForceRegulator(cfg, limit_n, t0 - round(dt * NS), depth_mm=0.0)
        lat_cycles = self.latency_s / dt
        x = 0.0  # the stage tip along the axis
        xv = 0.0
        target = 0.0
        pending: list[float] = []
        readings: list[Reading] = []
        track_v = 0.0
        ab = [self.wall.pos(0.0), 0.0, -1.0]  # alpha-beta state: position, velocity, last exposure (s)
        published: list[tuple[float, float]] = []  # (publish time, velocity)
        next_frame = 0.0
        rows: dict[str, list[float]] = {k: [] for k in ("t", "f", "cmd", "tip", "wall", "dec")}
        n = round(self.duration_s * rate)
        for k in range(n):
            t = k * dt
            t_ns = t0 + round(t * NS)
            # The sensor: measured at the cycle's start, delivered latency_s later (the newest delivered one).
            f_true = self.wall.force(x, xv, t)
            if self.step_at_s is not None and t >= self.step_at_s and f_true > 0.0:
                f_true += self.step_n  # a lump pressing on the swab while it touches
            readings.append(Reading(t_ns, f_true + float(rng.normal(0.0, self.noise_n))))
            delivered = [r for r in readings if r.stamp_ns <= t_ns - round(self.latency_s * NS) + 1]
            reading = delivered[-1] if delivered else Reading(t0 - NS // 100, 0.0)
            if self.tracker == "ab":
                while next_frame <= t:
                    z = self.wall.pos(next_frame) + float(rng.normal(0.0, self.camera_noise_mm))
                    h = next_frame - ab[2] if ab[2] >= 0 else 1 / 30
                    pred = ab[0] + ab[1] * h
                    ab = [pred + self.ab_gains[0] * (z - pred), ab[1] + self.ab_gains[1] / h * (z - pred), next_frame]
                    published.append((next_frame + self.camera_latency_s, ab[1]))
                    next_frame += 1 / 30
                seen = [v for tp, v in published if tp <= t]
                track_v = seen[-1] if seen else 0.0
                del published[:-3]
            elif k % 2 == 0 or k < 1:  # the camera's 30 Hz, roughly: a new estimate every other cycle
                track_v = self.wall.vel(t - self.track_lag_s) + float(rng.normal(0.0, self.track_noise_mm_s))
            cmd: Command = reg.step(t_ns, reading, track_v)
            pending.append(cmd.depth_mm)
            if len(pending) > 1:
                target = pending.pop(0)
            for _ in range(SUB):
                h = dt / SUB
                nx = x + (target - x) * (1 - math.exp(-h / self.stage_tau_s))
                xv = (nx - x) / h
                x = nx
            rows["t"].append(t)
            rows["f"].append(f_true)
            rows["cmd"].append(cmd.depth_mm)
            rows["tip"].append(x)
            rows["wall"].append(self.wall.pos(t))
            rows["dec"].append(list(Decision).index(cmd.decision))
            del readings[:-int(lat_cycles) - 3]
        return {k: np.asarray(v) for k, v in rows.items()}


def stats(out: dict[str, np.ndarray], setpoint: float = 0.8, settle_s: float = 1.0) -> dict[str, float]:
    reg = out["dec"] == list(Decision).index(Decision.REGULATE)
    first = int(np.argmax(reg)) if reg.any() else len(reg)
    t_first = out["t"][first] if first < len(reg) else math.inf
    contact = reg & (out["t"] >= t_first + settle_s)
    f = out["f"][contact]
    return {
        "in_window": float(np.mean((f >= 0.3) & (f <= 1.5))) if f.size else 0.0,
        "rms": float(np.sqrt(np.mean((f - setpoint) ** 2))) if f.size else math.inf,
        "peak": float(out["f"].max()),
        "t_contact": float(t_first),
        "regulated_s": float(contact.sum() / 50.0),
    }


MOVING = [(6.0, 3.0, 0.5), (12.0, -3.0, 0.5), (16.0, 2.0, 0.4)]  # jerks: (start s, mm, duration s)


@pytest.mark.parametrize("noise_n,latency_s", [(0.02, 0.02), (0.05, 0.04)])
@pytest.mark.parametrize("stiffness", [0.3, 1.0, 3.0])
def test_holds_the_setpoint_on_a_moving_wall(stiffness: float, noise_n: float, latency_s: float) -> None:
    """5 mm at 0.3 Hz, drift and three 2-3 mm jerks, 20 s: inside the window >= 95 % of the contact time, RMS
    error <= 0.2 N, peak < 2 N, never a retract or a lost contact, within the speed and acceleration limits."""
    cfg = ForceControl()
    for seed, phase in ((1, 0.0), (2, 2.0)):
        wall = Wall(stiffness_n_per_mm=stiffness, phase_rad=phase, jerks=MOVING)
        out = Rig(wall, noise_n=noise_n, latency_s=latency_s, seed=seed).run(cfg)
        s = stats(out)
        assert s["t_contact"] < 4.0, s
        assert s["regulated_s"] > 15.0, s  # in contact to the end: no retract, no lost contact
        assert s["in_window"] >= 0.95 and s["rms"] <= 0.2 and s["peak"] < 2.0, s
        v = np.diff(out["cmd"]) * cfg.rate_hz
        assert np.abs(v).max() <= cfg.max_speed_mm_s + 1e-9
        assert np.abs(np.diff(v)).max() * cfg.rate_hz <= cfg.max_accel_mm_s2 + 1e-6


@pytest.mark.parametrize("noise_n,latency_s", [(0.02, 0.02), (0.05, 0.04)])
def test_the_tip_cameras_track_holds_a_soft_wall(noise_n: float, latency_s: float) -> None:
    """Fed forward from a model of today's tool/track (30 Hz, 0.3 mm detections, alpha-beta 0.53/0.20,
    25 ms to publish: ~4 mm/s velocity noise) a 0.3 N/mm wall is held to the targets. (A stiffer one is not:
    docs/task-machine.md "Force regulation" gives the numbers and what the track must become.)"""
    cfg = ForceControl()
    for seed, phase in ((1, 0.0), (2, 2.0)):
        wall = Wall(stiffness_n_per_mm=0.3, phase_rad=phase, jerks=MOVING)
        s = stats(Rig(wall, noise_n=noise_n, latency_s=latency_s, seed=seed, tracker="ab").run(cfg))
        assert s["regulated_s"] > 15.0 and s["in_window"] >= 0.95 and s["rms"] <= 0.2 and s["peak"] < 2.0, s


def test_the_feedforward_is_what_follows_the_mouth() -> None:
    """Without the tracked mouth velocity the same stiff moving wall is not held: the feed-forward carries it."""
    cfg = ForceControl()
    wall = Wall(stiffness_n_per_mm=3.0, jerks=MOVING)
    with_ff = stats(Rig(wall, seed=3).run(cfg))
    without = stats(Rig(wall, seed=3).run(msgspec.structs.replace(cfg, feedforward=0.0)))
    assert with_ff["rms"] <= 0.2 and with_ff["in_window"] >= 0.95, with_ff
    assert without["rms"] > 2 * with_ff["rms"] or without["regulated_s"] < 10.0, without


def test_deterministic() -> None:
    """The same inputs in the same order give the same commands, bit for bit (replay)."""
    cfg = ForceControl()
    wall = Wall(stiffness_n_per_mm=1.5, jerks=MOVING)
    a = Rig(wall, seed=7, duration_s=8.0).run(cfg)
    b = Rig(wall, seed=7, duration_s=8.0).run(cfg)
    assert a["cmd"].tobytes() == b["cmd"].tobytes() and a["dec"].tobytes() == b["dec"].tobytes()


def _script(cfg: ForceControl, forces: list[float], limit: float = 2.0, mouth: float = 0.0) -> list[Command]:
    """Drive the regulator with one fresh reading per cycle, stamped 20 ms before it."""
    t0 = 5 * NS
    dt = round(NS / cfg.rate_hz)
    reg = ForceRegulator(cfg, limit, t0, depth_mm=0.0)
    return [reg.step(t0 + (k + 1) * dt, Reading(t0 + (k + 1) * dt - 20_000_000, f), mouth)
            for k, f in enumerate(forces)]


@pytest.mark.parametrize("stiffness", [0.3, 3.0])
def test_retracts_at_once_on_a_force_step_above_the_limit(stiffness: float) -> None:
    """The wall lurches in (a 1.5 N step on top of the regulated force): the first cycle whose reading is at
    or above the limit decides `retract`, the stage backs off retract_mm relative to the mouth from there at
    retract speed (never deeper again) and stays out; the force falls below the limit within the latency."""
    cfg = ForceControl()
    rig = Rig(Wall(stiffness_n_per_mm=stiffness), seed=4, duration_s=12.0, step_at_s=8.0, step_n=1.5)
    out = rig.run(cfg)
    dec = out["dec"]
    retract = list(Decision).index(Decision.RETRACT)
    k = int(np.argmax(dec == retract))
    assert dec[k] == retract and (dec[k:] == retract).all()
    # The reading that tripped it: the step's first one delivered (latency_s = 30 ms: 2 cycles after 8.0 s).
    t_step = int(np.argmax(out["t"] >= 8.0))
    assert k <= t_step + 2, (k, t_step)
    rel = out["cmd"] - np.cumsum(np.r_[0.0, np.diff(out["wall"])])  # depth relative to the moving wall
    # Backing off every cycle at retract speed until retract_mm out (relative to the mouth), then following
    # the tracked mouth out of contact (its tracking error aside), never back in; the force is gone.
    back = rel[k - 1] - cfg.retract_mm
    j = k + int(np.argmax(rel[k:] <= back + 0.3))
    assert np.all(np.diff(rel[k - 1:j]) < 0)
    assert j - k <= math.ceil(cfg.retract_mm / cfg.retract_speed_mm_s * cfg.rate_hz) + 2, (j, k)
    assert rel[j:].max() <= back + 1.0
    # Falling once the back-off reaches the stage (two cycles' delay), below the limit a cycle later however
    # soft the wall, off it once backed off.
    f = out["f"]
    assert np.all(np.diff(f[k + 3:j + 1]) <= 0) and f[k + 4:].max() < 2.0 and f[j:].max() == 0.0


def test_retract_is_latched_and_checked_before_the_law() -> None:
    cfg = ForceControl()
    cmds = _script(cfg, [0.0] * 5 + [0.5, 0.8, 2.0, 0.8, 0.8, 0.0, 0.0])
    assert [c.decision for c in cmds[:7]] == [Decision.SEEK] * 5 + [Decision.REGULATE] * 2
    assert all(c.decision is Decision.RETRACT for c in cmds[7:])
    assert cmds[7].velocity_mm_s < 0 and "limit" in cmds[7].reason
    assert all(b.depth_mm <= a.depth_mm for a, b in itertools.pairwise(cmds[7:]))
    assert cmds[-1].depth_mm == pytest.approx(cmds[6].depth_mm - cfg.retract_mm) or \
        cmds[-1].depth_mm > cmds[6].depth_mm - cfg.retract_mm  # on its way back at retract speed


def test_lost_contact_after_lost_after_s() -> None:
    """In contact, then nothing: `lost_contact` once the force stayed below lost_n for lost_after_s."""
    cfg = ForceControl()
    forces = [0.0] * 3 + [0.8] * 10 + [0.0] * 30
    cmds = _script(cfg, forces)
    first_low = 13
    k = next(i for i, c in enumerate(cmds) if c.decision is Decision.LOST_CONTACT)
    assert k == first_low + round(cfg.lost_after_s * cfg.rate_hz)
    assert all(c.decision is Decision.REGULATE for c in cmds[3:k])


def test_no_contact_within_the_travel() -> None:
    """No wall: the seek stops at max_depth_mm (relative to the mouth, which moves) and decides lost contact."""
    cfg = ForceControl(max_depth_mm=2.0)
    cmds = _script(cfg, [0.0] * 60, mouth=1.0)
    lost = [c for c in cmds if c.decision is Decision.LOST_CONTACT]
    assert lost and "no contact" in lost[0].reason
    t = [(c.t_ns - cmds[0].t_ns) * 1e-9 for c in cmds]
    assert all(c.depth_mm - 1.0 * (ti + 1 / cfg.rate_hz) <= 2.0 + 1e-9 for c, ti in zip(cmds, t, strict=True))


def test_stale_or_bad_reading_retracts() -> None:
    cfg = ForceControl()
    reg = ForceRegulator(cfg, 2.0, 0)
    assert reg.step(20_000_000, Reading(0, 0.0)).decision is Decision.SEEK
    c = reg.step(200_000_000, Reading(0, 0.0))  # 0.2 s old: above max_age_s
    assert c.decision is Decision.RETRACT and "stale" in c.reason
    reg = ForceRegulator(cfg, 2.0, 0)
    assert reg.step(20_000_000, Reading(10_000_000, math.nan)).decision is Decision.RETRACT
    with pytest.raises(ValueError):
        reg.step(20_000_000, Reading(10_000_000, 0.0))  # time must advance


def test_config_section_and_its_bounds() -> None:
    """configs/procedure.toml's [sample.force_control] parses; a setpoint outside the window is refused."""
    import tomllib

    with open("configs/procedure.toml", "rb") as f:
        raw = tomllib.load(f)
    params = msgspec.convert(raw, ProcedureConfig)
    fc = params.sample.force_control
    assert params.sample.force_min_n <= fc.setpoint_n <= params.sample.force_max_n
    bad = dict(raw, sample=dict(raw["sample"], force_control=dict(raw["sample"]["force_control"], setpoint_n=1.8)))
    with pytest.raises(msgspec.ValidationError, match="setpoint"):
        msgspec.convert(bad, ProcedureConfig)
    with pytest.raises(msgspec.ValidationError, match="lost_n"):
        msgspec.convert({"lost_n": 0.4}, ForceControl)
    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"bandwidth_rad_s": -1.0}, ForceControl)


def test_a_fast_rising_force_retracts_before_a_reading_reaches_the_limit() -> None:
    """trend_horizon_s: a force climbing 20 N/s (a wall coming at the swab) is retracted from on the reading
    that, with its rise over the horizon, reaches the limit; without it, only a reading at the limit does."""
    rising = [0.0] * 3 + [0.8, 0.8, 1.2, 1.6, 1.85, 2.1]
    on = _script(msgspec.structs.replace(ForceControl(), trend_horizon_s=0.05), rising)
    off = _script(ForceControl(), rising)
    k_on = next(i for i, c in enumerate(on) if c.decision is Decision.RETRACT)
    k_off = next(i for i, c in enumerate(off) if c.decision is Decision.RETRACT)
    assert rising[k_on] < 2.0 and "rising" in on[k_on].reason and k_off == len(rising) - 1 and k_on < k_off
    steady = _script(msgspec.structs.replace(ForceControl(), trend_horizon_s=0.05),
                     [0.0] * 3 + [0.8 + 0.05 * (-1) ** i for i in range(40)])
    assert all(c.decision is not Decision.RETRACT for c in steady)  # noise is not a rise
