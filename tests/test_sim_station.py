"""The station is physically plausible and reachable: from its own station pose, with the stage (docs/station.md)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from services.robot_model.robot import load_model
from services.sim import reach
from services.station.station import StationConfig, build, load_station

from .conftest import ROOT

MODEL = load_model(ROOT / "configs/robot.toml")
STATION = load_station(ROOT / "configs/station.toml")


def test_every_task_pose_is_reachable_from_its_station_with_margin():
    travel = np.asarray(STATION.cfg.stage.travel_mm)
    for t in reach.task_poses(STATION):
        off = reach.stage_offset(STATION, MODEL, t)
        # Stage offsets keep a 10 % margin to the travel limits.
        assert np.all(np.abs(off) <= 0.9 * travel), (t.name, off)
        base = STATION.station_base(t.station).copy()
        base[:3, 3] += base[:3, :3] @ off
        r = reach.solve_from(STATION, MODEL, t, base, reach.nominal_alpha(STATION, t.station), 1.0)
        assert r.reachable, (t.name, r.reason)
        # The nominal configurations stay well inside the 85 deg section limits.
        assert np.max(np.abs(r.alpha) / MODEL.limit) <= 0.6, (t.name, np.degrees(r.alpha))


def test_one_base_pose_cannot_serve_the_whole_procedure():
    """Why there is a base stage: no station pose reaches another station's task, and the robot cannot
    move along its own tool axis (an insertion) by more than a few mm without turning that axis."""
    tasks = {t.station: t for t in reach.task_poses(STATION)}
    for name, t in tasks.items():
        for other in ("swab_holder", "patient", "tube_rack"):
            if other == name:
                continue
            base = STATION.station_base(other)
            # Farther than the straight robot (plus swab) reaches: unreachable without any IK.
            reach_mm = MODEL.S.sum() + MODEL.d.sum() + MODEL.cup_mm + (MODEL.swab_mm if t.swab_held else 0.0)
            if np.linalg.norm(t.point - base[:3, 3]) > reach_mm:
                continue
            r = reach.solve_from(STATION, MODEL, t, base, reach.nominal_alpha(STATION, other), 3.0)
            assert not r.reachable, (t.name, other)
    for spec in STATION.cfg.stations:
        back, fwd = reach.axial_travel(MODEL, reach.nominal_alpha(STATION, spec.name), spec.swab_held, 3.0)
        assert back + fwd < 25.0, (spec.name, back, fwd)
    # The swab needs 85 mm into a tube and 90 mm behind the lips: far beyond that.
    assert STATION.cfg.swab.breakpoint_mm + 5.0 > 25.0


def test_break_off_bend_is_reachable_with_the_stage():
    res = reach.break_tilt(STATION, MODEL, STATION.cfg.rack.tubes[1].name)
    ok = [r for r in res if r["within_travel"] and r["direction_residual_deg"] < 0.5]  # type: ignore[operator]
    assert ok, res


def test_marker_ids_unique_and_objects_sized():
    ids = [mk.id for mk in STATION.markers]
    assert len(set(ids)) == len(ids)
    assert STATION.cfg.rack.inner_depth_mm > STATION.cfg.swab.breakpoint_mm
    # Tubes are 16 mm tubes: inner radius 6.5 mm fits the 5 mm swab head.
    assert STATION.cfg.rack.inner_radius_mm * 2 > STATION.cfg.swab.head_diameter_mm


def test_bad_station_is_rejected_with_the_item_named():
    raw = msgspec.toml.decode((ROOT / "configs/station.toml").read_bytes())
    raw["swab"]["breakpoint_mm"] = 200.0
    with pytest.raises(ValueError, match="breakpoint_mm"):
        build(msgspec.convert(raw, StationConfig))
    raw = msgspec.toml.decode((ROOT / "configs/station.toml").read_bytes())
    raw["rack"]["marker"]["id"] = raw["holder"]["marker"]["id"]
    with pytest.raises(ValueError, match="marker ids"):
        build(msgspec.convert(raw, StationConfig))
