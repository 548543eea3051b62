"""The trial's simulated patients: each one's seeded draw and the per-stack config overlay that makes it."""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from benchutil import config_copy

# The ranges every patient is drawn from (docs/trial.md explains each). Placement: each station object's offset
# from its drawing in the simulator's world, per world axis (x, y, z), mm. The stage parks at the station's
# nominal pose and the locate finds the object from its marker; a few mm keeps the marker well inside the
# survey view and the fine move well inside the stage's 150 mm travel.
PLACEMENT_MM = (3.0, 3.0, 2.0)
# Model error (the simulator's true robot vs the controller's model; the paper's sec. 4.1: about 1 mm at the
# tip): each cable's pretension offset, the sheets' extra bend and the gravity sag, uniform in these ranges
# (configs/sim.toml's defaults, 0.01 mm / 0.004 / 0.012 rad/m, sit inside them).
PRETENSION_MM = 0.02
BEND_GAIN = (0.0, 0.008)
SAG_RAD_PER_M = (0.006, 0.018)
# Posterior pharyngeal wall stiffness under the swab head, log-uniform. An estimate, not a measurement (docs/trial.md
# "Wall stiffness"): flat-punch indentation k = 2 a E / (1 - nu^2) with the swab head's radius a ~ 1.3 mm and soft
# tissue's modulus E ~ 20-100 kPa gives 0.07-0.35 N/mm; the thin layer over the spine stiffens it up to ~3x.
# The stress sweep beyond it: `--stiffness 1 3`.
STIFFNESS_N_PER_MM = (0.1, 1.0)
# Grasps that fail to seal before one holds ([sim] seal_failures): mostly none; the procedure re-grasps twice
# ([pick] retries = 2), so 1-2 are recovered and the run goes on.
SEAL_FAILURES = ((0, 0.86), (1, 0.10), (2, 0.04))
# Head motion, the trial: +-5 mm at 0.3 Hz on every axis (phases from the seed), the default slow
# drift and a flinch of 1.5-3 mm about once a minute (services/sim/patient.py).
MOTION: dict[str, Any] = {"amplitude_mm": [5.0, 5.0, 5.0], "frequency_hz": [0.3, 0.3], "drift_mm": 1.5,
                          "jerk_mm": 3.0, "jerks_per_min": 1.0}
OBJECTS = ("holder", "patient", "rack")
# The devices' deadman margins on a loaded machine (tests/stack_util.FAST, bench/procedure.py MARGINS): a stall
# of this shared VM must not end a patient's run in a fault that says nothing about the procedure.
MARGINS: dict[str, dict[str, Any]] = {
    "motors.toml": {"motors": {"deadman_s": 0.5}},
    "platform.toml": {"platform": {"deadman_s": 0.5}, "backend": {"reply_timeout_s": 0.25}},
    "sim.toml": {"sim": {"stage": {"link_timeout_s": 0.5}}},
}


@dataclass(frozen=True)
class Patient:
    """One simulated patient: everything that differs from the next, drawn from (trial seed, index)."""

    index: int
    seed: int  # the trial's seed: patient i of seed s is always the same patient
    placement_mm: dict[str, list[float]]  # object -> world-axis offset
    pretension_mm: list[float]
    bend_gain: float
    sag_rad_per_m: float
    stiffness_n_per_mm: float
    seal_failures: int
    motion_seed: int
    sensor_seed: int

    @property
    def name(self) -> str:
        return f"s{self.seed}-p{self.index:02d}"

    def as_row(self) -> dict[str, Any]:
        d = asdict(self)
        d["name"] = self.name
        return d


def draw(seed: int, index: int, stiffness: tuple[float, float] = STIFFNESS_N_PER_MM) -> Patient:
    """Patient `index` of trial `seed`: its own generator, so any patient is drawn alone (a rerun of one)."""
    rng = np.random.default_rng([seed, index])
    place = {o: [round(float(rng.uniform(-a, a)), 3) for a in PLACEMENT_MM] for o in OBJECTS}
    pre = [round(float(x), 4) for x in rng.uniform(-PRETENSION_MM, PRETENSION_MM, 8)]
    bend = round(float(rng.uniform(*BEND_GAIN)), 5)
    sag = round(float(rng.uniform(*SAG_RAD_PER_M)), 5)
    lo, hi = stiffness
    k = round(float(math.exp(rng.uniform(math.log(lo), math.log(hi)))), 3)
    u = float(rng.uniform())
    seal, acc = 0, 0.0
    for n, p in SEAL_FAILURES:
        acc += p
        if u < acc:
            seal = n
            break
    ms, ss = (int(x) for x in rng.integers(0, 2**31, 2))
    return Patient(index=index, seed=seed, placement_mm=place, pretension_mm=pre, bend_gain=bend,
                   sag_rad_per_m=sag, stiffness_n_per_mm=k, seal_failures=seal, motion_seed=ms, sensor_seed=ss)


def overlay(p: Patient, head_motion: bool) -> dict[str, dict[str, Any]]:
    """The patient as config tables (file -> nested table), merged over configs/ for its stack."""
    motion: dict[str, Any] = {"enabled": head_motion, "seed": p.motion_seed}
    if head_motion:
        motion.update(copy.deepcopy(MOTION))
    return {
        "sim.toml": {"sim": {
            "seal_failures": p.seal_failures,
            "model_error": {"pretension_mm": p.pretension_mm, "bend_gain": p.bend_gain,
                            "sag_rad_per_m": p.sag_rad_per_m},
            "patient": {"motion": motion, "wall": {"enabled": True, "stiffness_n_per_mm": p.stiffness_n_per_mm}},
            "force_sensor": {"enabled": True, "seed": p.sensor_seed},
        }},
        # tool/track is made only while subscribed: the trial measures the tracking error during sampling.
        "vision.toml": {"vision": {"tracking": {"enabled": True}}},
    }


def config_dir(root: Path, tmp: Path, p: Patient, head_motion: bool, monitor: bool,
               extra: list[dict[str, dict[str, Any]]] | None = None) -> Path:
    """configs/ copied into `tmp` with the patient's overlay, the margins and `extra` merged in (in that order);
    the simulator's station.toml moves the objects; ledger and pseudonym key in `tmp`."""
    d = config_copy(root, tmp, MARGINS, overlay(p, head_motion), *(extra or []))
    st = tomllib.loads((d / "station.toml").read_text())
    for obj, off in p.placement_mm.items():
        xyz = st[obj]["pose"]["xyz_mm"]
        st[obj]["pose"]["xyz_mm"] = [round(a + b, 3) for a, b in zip(xyz, off, strict=True)]
    (d / "station.toml").write_text(tomli_w.dumps(st))
    if not monitor:
        stack = tomllib.loads((d / "stack.toml").read_text())
        stack["stack"]["services"] = [s for s in stack["stack"]["services"] if s["name"] != "monitor"]
        (d / "stack.toml").write_text(tomli_w.dumps(stack))
    return d


def parse_set(items: list[str]) -> dict[str, dict[str, Any]]:
    """`--set FILE:TABLE.KEY=VALUE` (VALUE is TOML, a bare word a string) as an overlay."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        f, sep, rest = item.partition(":")
        path, eq, raw = rest.partition("=")
        if not sep or not eq or not path or not f.endswith(".toml"):
            raise ValueError(f"--set {item!r}: expected FILE.toml:TABLE.KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = out.setdefault(f, {})
        *parents, leaf = path.split(".")
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = value
    return out
