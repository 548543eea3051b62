"""A closed-loop model of the force-regulated sampling for tests: moving mouth, wall, load cell, stage, track."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import ruckig

from services.task.forcectl import Decision, ForceControl, ForceRegulator, Reading
from services.task.mouthmotion import MouthMotion, MouthTracking
from services.vision.tracking import ConstantVelocity

MS = 1_000_000  # ns
REGULATE = list(Decision).index(Decision.REGULATE)
RETRACT = list(Decision).index(Decision.RETRACT)


def min_jerk(u: float) -> float:
    u = min(1.0, max(0.0, u))
    return 10 * u**3 - 15 * u**4 + 6 * u**5


@dataclass
class Head:
    """The mouth's motion in the station frame (mm; axis 0 = the mouth axis, + away from the robot): per axis a
    sine, a slow drift, and flinches as the simulator makes them (services/sim/patient.py: a minimum-jerk
    move over rise_s, held for hold_s, back over return_s)."""

    amp_mm: tuple[float, float, float] = (5.0, 5.0, 5.0)
    freq_hz: tuple[float, float, float] = (0.3, 0.3, 0.3)
    phase_rad: tuple[float, float, float] = (0.0, 1.0, 2.0)
    drift_mm_s: tuple[float, float, float] = (0.05, -0.05, 0.03)
    # (start s, displacement mm per axis, rise s): held 0.5 s, back over 1.5 s
    flinches: list[tuple[float, tuple[float, float, float], float]] = field(default_factory=list)

    def pos(self, t: float) -> np.ndarray:
        x = np.array([a * math.sin(2 * math.pi * f * t + p) + d * t for a, f, p, d in
                      zip(self.amp_mm, self.freq_hz, self.phase_rad, self.drift_mm_s, strict=True)])
        for t0, mm, rise in self.flinches:
            s = min_jerk((t - t0) / rise) - min_jerk((t - t0 - rise - 0.5) / 1.5)
            x += s * np.asarray(mm)
        return x

    def vel(self, t: float, h: float = 1e-4) -> np.ndarray:
        return (self.pos(t + h) - self.pos(t - h)) / (2 * h)


class Stage:
    """The sim stage's servo follower (services/sim/stage_servo.py's law, configs/sim.toml's values): Ruckig
    online per physics step toward the last setpoint moved on along its velocity for extrapolate_s, met where
    it will be lookahead_s on (at least that long: an intercept), the stage's accel and jerk limits."""

    def __init__(self, accel: float = 1000.0, jerk: float = 10000.0, speed: float = 30.0, dt: float = 0.01,
                 extrapolate_s: float = 0.05, lookahead_s: float = 0.04, tau_s: float = 0.0,
                 lag_s: float = 0.0, per_axis: bool = False) -> None:
        self.otg = ruckig.Ruckig(3, dt)
        self.inp = ruckig.InputParameter(3)
        self.out = ruckig.OutputParameter(3)
        self.inp.max_acceleration = [accel] * 3
        self.inp.max_jerk = [jerk] * 3
        self.inp.max_velocity = [speed] * 3
        self.inp.target_acceleration = [0.0] * 3
        # per_axis: one single-axis Ruckig per drive (the sim's choice since its per-axis change), else one for all
        self.per_axis = per_axis
        self.axes = [(ruckig.Ruckig(1, dt), ruckig.InputParameter(1), ruckig.OutputParameter(1)) for _ in range(3)]
        for _, inp, _ in self.axes:
            inp.max_acceleration, inp.max_jerk, inp.max_velocity = [accel], [jerk], [speed]
            inp.target_acceleration = [0.0]
        self.pos, self.vel, self.acc = np.zeros(3), np.zeros(3), np.zeros(3)
        self.target, self.target_vel, self.age, self.ex = np.zeros(3), np.zeros(3), 0.0, extrapolate_s
        self.speed, self.dt, self.tau_s, self.lag_s, self.lookahead = speed, dt, tau_s, lag_s, lookahead_s

    def set(self, target: np.ndarray, vel: np.ndarray) -> None:
        self.target, self.target_vel, self.age = target.copy(), np.clip(vel, -self.speed, self.speed), 0.0

    def step(self) -> None:
        vel = self.target_vel if self.age < self.ex else np.zeros(3)
        ahead = min(self.age, self.ex)
        self.age += self.dt
        inp = self.inp
        inp.current_position, inp.current_velocity = self.pos.tolist(), self.vel.tolist()
        inp.current_acceleration = self.acc.tolist()
        goal = self.target + self.target_vel * ahead
        if self.lag_s > 0.0:  # round A's plant (tests/test_forcectl.py): a first-order lag onto the target
            new = self.pos + (goal - self.pos) * (1.0 - math.exp(-self.dt / self.lag_s))
            self.vel, self.pos = (new - self.pos) / self.dt, new
            return
        if self.tau_s > 0.0:  # velocity interface: the feed-forward plus a proportional pull onto the target
            inp.control_interface = ruckig.ControlInterface.Velocity
            inp.target_velocity = np.clip(vel + (goal - self.pos) / self.tau_s, -self.speed, self.speed).tolist()
        elif self.per_axis:
            aim = goal + self.target_vel * self.lookahead
            for i, (otg, ai, ao) in enumerate(self.axes):
                ai.current_position, ai.current_velocity = [self.pos[i]], [self.vel[i]]
                ai.current_acceleration = [self.acc[i]]
                ai.target_position, ai.target_velocity = [aim[i]], [vel[i]]
                ai.minimum_duration = self.lookahead
                otg.update(ai, ao)
                self.pos[i], self.vel[i], self.acc[i] = ao.new_position[0], ao.new_velocity[0], ao.new_acceleration[0]
            return
        else:
            inp.target_position = (goal + self.target_vel * self.lookahead).tolist()
            inp.target_velocity = vel.tolist()
            inp.minimum_duration = self.lookahead
        self.otg.update(inp, self.out)
        self.pos = np.asarray(self.out.new_position)
        self.vel = np.asarray(self.out.new_velocity)
        self.acc = np.asarray(self.out.new_acceleration)


@dataclass
class Loop:
    """The force loop as the task runs it (one regulator step per fresh force reading, 50 Hz), around the plant:
    - the wall: k * penetration + c * rate (the wall's own motion included), rest_mm ahead of the start;
    - the load cell: first-order lag (bandwidth_hz) sampled at 100 Hz with the physics; the tool head reads it at
      50 Hz with Gaussian noise, the task gets it force_latency_s (drawn per run, +- jitter_s) later;
    - the stage: the platform's 50 Hz cycle takes the newest setpoint moved on along its velocity since it
      arrived (services/platform/servo.py), the sim applies it at its next physics step (Stage);
    - the track: 30 Hz exposures of the mouth in the robot base frame (mouth - stage) with camera_noise_mm per
      axis, the tool head's constant-velocity filter (services/vision/tracking.py, its defaults), published
      track_latency_s (a range, per frame) after the exposure, predicted to then; the task turns it into the
      station frame at the exposure (pose - velocity * age + the stage offset then) for MouthMotion.
    Axis 0 is regulated (the regulator's depth); axes 1, 2 follow the estimated mouth position."""

    head: Head
    stiffness_n_per_mm: float = 1.0
    damping_n_s_per_mm: float = 0.02
    rest_mm: float = 8.0
    noise_n: float = 0.03
    bias_n: float = 0.03
    bandwidth_hz: float = 30.0
    force_latency_s: tuple[float, float] = (0.02, 0.04)  # the run's latency drawn in this range, +-jitter_s
    jitter_s: float = 0.003
    camera_noise_mm: float = 0.3
    track_latency_s: tuple[float, float] = (0.04, 0.07)
    # "mouthmotion"; "ideal": the true mouth; "track": the tool head's velocity as it is (round A's finding);
    # "none": no track at all (the stack at depth: the tip camera has lost the bite block's marker)
    estimator: str = "mouthmotion"
    seed: int = 0
    duration_s: float = 20.0
    limit_n: float = 2.0
    lead_s: float = 0.04  # the mouth estimated this far ahead of the cycle (when the command moves the stage)
    # What the task feeds MouthMotion: "track" (tool/track's pose taken back to its exposure), "raw" (the
    # exposure's detection, tool/detections).
    source: str = "track"
    sync: bool = True  # (per_axis off) one Ruckig for the three axes time-synchronises them (its default)
    stage_tau_s: float = 0.0  # > 0: the stage follows with Ruckig's velocity interface (see Stage)
    stage_lag_s: float = 0.0  # > 0: round A's first-order stage instead of Ruckig
    # The sim follower's intercept and one Ruckig per axis: configs/sim.toml's servo_lookahead_s and
    # services/sim/stage_servo.py as HP reworks them this round (0.04 and one Ruckig for all at 49a7b9a).
    stage_lookahead_s: float = 0.06
    per_axis: bool = True
    physics_ms: int = 10  # the sim's physics step
    # The setpoint's axial velocity: "command" (the regulator's velocity) or "mouth" (the fed-forward mouth's)
    servo_velocity: str = "command"

    def run(self, cfg: ForceControl, tcfg: MouthTracking) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(self.seed)
        phase = rng.uniform(0.0, 0.02, 3)  # platform cycle, force sampling, camera: phases (s)
        base_f = rng.uniform(*self.force_latency_s)
        t0_ns = 1_000 * MS
        reg = ForceRegulator(cfg, self.limit_n, t0_ns - 20 * MS, 0.0)
        mm = MouthMotion(tcfg)
        stage = Stage(tau_s=self.stage_tau_s, lag_s=self.stage_lag_s, dt=self.physics_ms * 1e-3,
                      lookahead_s=self.stage_lookahead_s, per_axis=self.per_axis)
        if not self.sync:
            stage.inp.synchronization = ruckig.Synchronization.No
        kf: ConstantVelocity | None = None
        kf_ns = 0
        cell = 0.0
        sent: list[tuple[int, np.ndarray, np.ndarray]] = []  # servo setpoints: (arrival ns at the platform, ...)
        to_sim: list[tuple[int, np.ndarray, np.ndarray]] = []
        forces: list[tuple[int, Reading]] = []  # (delivery ns, reading)
        tracks: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # (delivery, exposure, pose, vel)
        hist: list[tuple[int, np.ndarray]] = []  # stage positions (the base/state the task would interpolate)
        rows: dict[str, list[float]] = {
            k: [] for k in ("t", "f", "dec", "v_err", "p_err", "lat_err", "fm", "x", "xv", "wall")}
        last_exposure = -1
        next_plat = round(phase[0] * 1e9)
        next_force = round(phase[1] * 1e9)
        next_cam = round(phase[2] * 1e9)
        lat_f = lat_t = 0
        last_track = 0.0
        for ms in range(round(self.duration_s * 1000)):
            t_ns = ms * MS
            t = ms * 1e-3
            if ms % self.physics_ms == 0:  # the physics step: stage, wall, load cell
                while to_sim and to_sim[0][0] <= t_ns:
                    _, tgt, vel = to_sim.pop(0)
                    stage.set(tgt, vel)
                stage.step()
                hist.append((t_ns, stage.pos.copy()))
                wall = self.rest_mm + self.head.pos(t)[0]
                pen = stage.pos[0] - wall
                rate = stage.vel[0] - self.head.vel(t)[0]
                f = max(0.0, self.stiffness_n_per_mm * pen + self.damping_n_s_per_mm * rate) if pen > 0 else 0.0
                cell += (f - cell) * (1 - math.exp(-2 * math.pi * self.bandwidth_hz * self.physics_ms * 1e-3))
                rows["t"].append(t)
                rows["f"].append(f)
                rows["dec"].append(list(Decision).index(reg.decision))
                rows["x"].append(float(stage.pos[0]))
                rows["xv"].append(float(stage.vel[0]))
                rows["wall"].append(wall)
            if t_ns >= next_force:  # the tool head samples the load cell (the newest physics value)
                lat_f = max(lat_f, round((base_f + rng.uniform(-1, 1) * self.jitter_s) * 1e9) + t_ns)
                forces.append((lat_f, Reading(t0_ns + t_ns, cell + self.bias_n + float(rng.normal(0, self.noise_n)))))
                next_force += 20 * MS
            if t_ns >= next_cam:  # an exposure: the bite block in the base frame, the tool head's filter
                z = self.head.pos(t) - stage.pos + rng.normal(0, self.camera_noise_mm, 3)
                if kf is None:
                    kf = ConstantVelocity(z, 0.3, 200.0, 20.0)
                else:
                    kf.update(z, (t_ns - kf_ns) * 1e-9)
                kf_ns = t_ns
                lat_t = max(lat_t, round(rng.uniform(*self.track_latency_s) * 1e9) + t_ns)
                x, _ = kf.predicted(min((lat_t - t_ns) * 1e-9, 0.2))
                if self.source == "raw":
                    x = np.stack([z, np.zeros(3)], axis=1)
                tracks.append((lat_t, t_ns, x[:, 0].copy(), x[:, 1].copy()))
                next_cam += round(1e9 / 30)
            while tracks and tracks[0][0] <= t_ns:  # the task's track input
                pub, exp_ns, pose, vel = tracks.pop(0)
                if exp_ns > last_exposure:
                    last_exposure = exp_ns
                    st = next(p for tt, p in reversed(hist) if tt <= exp_ns)
                    last_track = float(vel[0])
                    mm.update(t0_ns + exp_ns, tuple(pose - vel * (pub - exp_ns) * 1e-9 + st))
            if t_ns >= next_plat:  # the platform cycle: the newest setpoint that arrived, to the sim
                while len(sent) > 1 and sent[1][0] <= t_ns:
                    sent.pop(0)
                if sent and sent[0][0] <= t_ns:  # moved on along its velocity since it arrived (<= 2 cycles)
                    rx, tgt, vel = sent[0]
                    to_sim.append((t_ns + 3 * MS, tgt + vel * min(t_ns - rx, 40 * MS) * 1e-9, vel))
                next_plat += 20 * MS
            while forces and forces[0][0] <= t_ns:  # a fresh force reading: one regulator cycle
                _, reading = forces.pop(0)
                est = mm.estimate(t0_ns + t_ns + round(self.lead_s * 1e9))
                true_p, true_v = self.head.pos(t + self.lead_s), self.head.vel(t + self.lead_s)
                if self.estimator == "ideal":
                    est = (tuple(true_p), tuple(true_v))
                    v_ax = float(true_v[0])
                elif self.estimator == "track":
                    v_ax = last_track + float(stage.vel[0])  # the base-frame track plus the stage's motion
                elif self.estimator == "none":
                    est, v_ax = None, None
                else:
                    v_ax = None if est is None else est[1][0]
                cmd = reg.step(t0_ns + t_ns, reading, v_ax)
                if est is not None:
                    p, v = np.asarray(est[0]), np.asarray(est[1])
                    rows["v_err"].append(float((v_ax if v_ax is not None else 0.0) - true_v[0]))
                    rows["p_err"].append(float(np.linalg.norm(p - true_p)))
                    tgt = np.array([cmd.depth_mm, p[1], p[2]])
                    ax = cmd.velocity_mm_s if self.servo_velocity == "command" else cmd.feedforward_mm_s
                    vel = np.array([ax, v[1], v[2]])
                else:
                    tgt = np.array([cmd.depth_mm, stage.pos[1], stage.pos[2]])
                    ax = cmd.velocity_mm_s if self.servo_velocity == "command" else cmd.feedforward_mm_s
                    vel = np.array([ax, 0.0, 0.0])
                rows["lat_err"].append(float(np.linalg.norm(stage.pos[1:] - true_p[1:])))
                rows["fm"].append(reading.force_n)
                rows.setdefault("ct", []).append(t)
                rows.setdefault("cd", []).append(cmd.depth_mm)
                rows.setdefault("cv", []).append(cmd.velocity_mm_s)
                rows.setdefault("kfit", []).append(reg.stiffness_n_per_mm)
                rows.setdefault("pred", []).append(cmd.predicted_n)
                sent.append((t_ns + 2 * MS, tgt, vel))
        return {k: np.asarray(v) for k, v in rows.items()}


def stats(out: dict[str, np.ndarray], setpoint: float = 0.8, settle_s: float = 1.0) -> dict[str, float]:
    """In-window share, RMS error and peak of the true force while regulating (from settle_s after contact)."""
    reg = out["dec"] == REGULATE
    first = int(np.argmax(reg)) if reg.any() else len(reg)
    t_first = float(out["t"][first]) if first < len(reg) else math.inf
    on = reg & (out["t"] >= t_first + settle_s)
    f = out["f"][on]
    v = out["v_err"][len(out["v_err"]) // 5:]
    return {
        "in_window": float(np.mean((f >= 0.3) & (f <= 1.5))) if f.size else 0.0,
        "rms": float(np.sqrt(np.mean((f - setpoint) ** 2))) if f.size else math.inf,
        "peak": float(out["f"].max()),
        "t_contact": t_first,
        "regulated_s": float(on.sum() * (out["t"][1] - out["t"][0])),
        "retract": float((out["dec"] == RETRACT).any()),
        "v_rms": float(np.sqrt(np.mean(v**2))) if v.size else math.inf,
        "p_rms": float(np.sqrt(np.mean(pe ** 2))) if (pe := out["p_err"][len(out["p_err"]) // 5:]).size else math.inf,
        "lat_max": float(out["lat_err"][len(out["lat_err"]) // 5:].max()),
    }
