"""The simulator's cable FK (services/sim/cables.py) is robot_model's `cable_fk`, bit for bit, refusals included."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot_model import model as m
from services.robot_model.model import CableLengthError
from services.sim.cables import CableFk

from .test_sim_world import MODEL


def test_the_same_angles_bit_for_bit_as_the_model():
    fk, rng = CableFk(MODEL), np.random.default_rng(14)
    n = 0
    for i in range(4000):
        a = rng.uniform(-1.0, 1.0, 4) * MODEL.limit * (0.999 if i % 2 else 0.2)
        if i % 7 == 0:
            a[rng.integers(0, 4)] = 0.0  # a straight section: np.sinc's 0/0 stand-in
        L = m.cable_lengths(MODEL, a) + (rng.normal(0.0, 0.01, 8) if i % 3 else 0.0)  # pretension-like offsets
        for tol in (2.0, 0.5):
            try:
                ref = m.cable_fk(MODEL, L, tol_mm=tol).alpha
            except CableLengthError as exc:
                with pytest.raises(CableLengthError, match=str(exc).split(" needs")[0].split(" bend")[0]):
                    fk.alpha(L, tol)
                continue
            got = fk.alpha(L, tol)
            assert got.tobytes() == ref.tobytes(), (i, got - ref)
            n += 1
    assert n > 6000


@pytest.mark.parametrize("bad", [[np.nan] + [100.0] * 7, [100.0] * 7, [1e4] * 8])
def test_refused_lengths_raise_the_models_error(bad):
    with pytest.raises(ValueError) as want:
        m.cable_fk(MODEL, bad, tol_mm=2.0)
    with pytest.raises(type(want.value), match=str(want.value)[:40].replace("(", r"\(").replace(")", r"\)")):
        CableFk(MODEL).alpha(bad, 2.0)
