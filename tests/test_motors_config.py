"""configs/motors.toml against the kinematic model: home lengths, soft limits = cable range + margin."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest

from services.common.config import ConfigError
from services.motors.backends import REGISTRY, create_backend
from services.motors.backends.sim import SimBackend
from services.motors.config import Axis, SerialBackendConfig, axes, cable_ranges, load_config
from services.robot_model import model as kin
from services.robot_model.robot import load_model

from .conftest import ROOT

CONFIG = ROOT / "configs/motors.toml"
MODEL = load_model(ROOT / "configs/robot.toml")


def test_config_matches_the_kinematic_model():
    cfg = load_config(str(CONFIG))
    lo, hi = cable_ranges(MODEL)
    # The cable ranges agree with a brute-force grid over the joint box (which can only be narrower).
    g = np.linspace(-1, 1, 11)
    grid = np.array(list(itertools.product(g, g, g, g))) * MODEL.limit
    L = kin.cable_lengths_batch(MODEL, grid)
    assert (L.min(axis=0) >= lo - 1e-9).all() and (L.max(axis=0) <= hi + 1e-9).all()
    np.testing.assert_allclose(L.min(axis=0), lo, atol=0.05)
    home = kin.cable_lengths(MODEL, np.zeros(4))
    margin = cfg.motors.limit_margin_mm
    for i, m in enumerate(cfg.motors.motors):
        assert m.cable == MODEL.cable_names[i]
        assert m.home_mm == pytest.approx(home[i])
        assert m.min_mm == pytest.approx(lo[i] - margin, abs=0.011)
        assert m.max_mm == pytest.approx(hi[i] + margin, abs=0.011)
    # Whole-step limits lie inside the millimetre limits; home is step 0.
    for ax, m in zip(axes(cfg.motors), cfg.motors.motors, strict=True):
        assert m.min_mm - 1e-9 <= min(ax.mm_of(ax.min_steps), ax.mm_of(ax.max_steps))
        assert max(ax.mm_of(ax.min_steps), ax.mm_of(ax.max_steps)) <= m.max_mm + 1e-9
        assert ax.mm_of(0) == m.home_mm
        assert ax.mm_per_step == pytest.approx(2 * math.pi * 10.0 / 3200)


def _write(tmp_path, text: str):
    p = tmp_path / "motors.toml"
    p.write_text(text.replace('robot = "configs/robot.toml"', f'robot = "{ROOT / "configs/robot.toml"}"'))
    return str(p)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("min_mm = 33.27", "min_mm = 36.00"), "soft limits"),
        (("max_mm = 284.94", "max_mm = 300.00"), "soft limits"),
        (("home_mm = 124.0", "home_mm = 125.0"), "home_mm"),
        (('cable = "c2"', 'cable = "c9"'), "drive cables"),
        (("rate_hz = 100.0", "rate_hz = 0.0"), "rate_hz"),
        (('type = "sim"', 'type = "stepper9000"'), "type"),
        (("direction = 1", "direction = 2"), "direction"),
    ],
)
def test_bad_configs_are_refused_naming_the_field(tmp_path, edit, message):
    text = CONFIG.read_text()
    assert edit[0] in text
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_config(_write(tmp_path, text.replace(edit[0], edit[1], 1)))


def test_backend_registry_is_explicit():
    cfg = load_config(str(CONFIG))
    assert set(REGISTRY) == {"sim", "serial"}
    assert isinstance(create_backend(cfg.backend, axes(cfg.motors)), SimBackend)
    ser = create_backend(SerialBackendConfig(port="/dev/null-does-not-exist"), axes(cfg.motors))
    assert type(ser).__name__ == "SerialBackend"
    assert isinstance(axes(cfg.motors)[0], Axis)
