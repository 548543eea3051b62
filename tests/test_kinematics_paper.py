"""Paper reproduction: sec. 3.3 numbers, the refitted polynomials and where they stop being valid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.robot_model import paper
from services.robot_model import workspace as ws
from services.robot_model.robot import DEFAULT_CONFIG, load_model

MODEL = load_model(DEFAULT_CONFIG)
FITS = paper.fit_paper(MODEL)


@pytest.fixture(scope="module")
def series() -> dict[str, object]:
    return ws.series_workspace(MODEL, n=171)


def test_workspace_x_y_zmax_match_paper(series: dict[str, dict[str, list[float]]]) -> None:
    r = series["pm85"]
    assert [round(v, 2) for v in r["x"]] == [-104.48, 104.48]
    assert [round(v, 2) for v in r["y"]] == [-44.71, 44.71]
    assert r["z"][1] == pytest.approx(2 * 50 + 10 + 14)  # eq. (13)


def test_paper_z_min_is_the_85_0_configuration_not_the_minimum(series: dict[str, object]) -> None:
    assert series["z_at_85_0"] == pytest.approx(40.03, abs=0.01)  # type: ignore[arg-type]
    pm85 = series["pm85"]
    assert pm85["z"][0] == pytest.approx(37.479, abs=1e-3)  # type: ignore[index]
    assert [abs(v) for v in pm85["z_min_at_deg"]] == [85.0, 85.0]  # type: ignore[index]


def test_paper_cable_ranges_imply_r_14_75_and_alpha1_at_85() -> None:
    imp = paper.implied_cable_radius(35.61, 75.47, MODEL)
    assert imp["alpha_deg"] == pytest.approx(85.0, abs=0.02)
    assert imp["radius_mm"] == pytest.approx(14.75, abs=0.01)
    var = ws.series_workspace(ws.paper_variant(MODEL, 14.75), n=171)
    assert [round(v, 2) for v in var["pm85"]["c1"]] == [35.61, 75.47]
    assert [round(v, 2) for v in var["alpha1_at_85"]["c3"]] == [95.15, 135.01]
    # With the stated r = 15 mm the model differs by ~0.34 mm at both ends (not tuned away).
    ours = ws.series_workspace(MODEL, n=171)["pm85"]["c1"]
    assert ours[0] == pytest.approx(35.27, abs=0.01) and ours[1] == pytest.approx(75.81, abs=0.01)


def test_fits_are_good_inside_and_invalid_outside_the_fitted_range() -> None:
    err = paper.fit_errors(MODEL, FITS, samples=501)
    inside, outside = err["fitted_0_to_85"], err["outside_-85_to_0"]
    assert inside["eq25_dl2_mm"]["max"] < 1e-4
    assert inside["eq27_dl0_mm"]["max"] < 1e-5
    assert inside["eq46_alpha2_rad"]["max"] < 1e-3
    assert inside["eq47_alpha1_rad"]["max"] < 0.1
    assert outside["eq25_dl2_mm"]["max"] > 0.1
    assert outside["eq46_alpha2_rad"]["max"] > 1.0
    assert outside["eq46_47_tip_mm"]["max"] > 10.0
    assert inside["exact_ik_tip_mm"]["max"] < 1e-9 and outside["exact_ik_alpha_rad"]["max"] < 1e-9


def test_fit_shapes_and_eq47_term_order() -> None:
    assert len(FITS.p25) == 9 and len(FITS.p27) == 10 and len(FITS.p46) == 10 and len(FITS.p47) == 21
    assert paper.EQ47_TERMS[:6] == ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))
    a = np.radians([30.0, 50.0])
    p = paper.paper_ik(FITS, np.array([[0.0, float(paper.y_exact(MODEL, a[1])), 0.0]]))
    assert p[0, 1] == pytest.approx(a[1], abs=1e-3)
    assert math.isfinite(float(paper.eval_alpha1(FITS, np.array(50.0), np.array(20.0))))


def test_workspace_cli_writes_plots(tmp_path: object, capsys: pytest.CaptureFixture[str]) -> None:
    import json
    from pathlib import Path

    out = Path(str(tmp_path))
    assert ws.main(["--out", str(out), "--samples", "2000"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert {"series_unit", "robot", "paper_sec33", "paper_fits_error"} <= set(data)
    assert {p.name for p in out.glob("*.png")} == {
        "workspace_series_unit.png",
        "workspace_robot.png",
        "paper_fit_errors.png",
    }
