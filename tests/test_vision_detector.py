"""Localisation accuracy of detector + renderer in-process, and the base-frame transform."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.robot_model import model as m
from services.robot_model.robot import load_model
from services.station import geometry as g
from services.station.station import load_station
from services.vision.config import DetectorConfig, Intrinsics, MarkerConfig, RenderParams, load_config
from services.vision.detector import FiducialDetector, to_base
from services.vision.render import MarkerRenderer, MarkerView

from .conftest import ROOT

INTR = Intrinsics()
MARKERS = {i: MarkerConfig(i, f"obj{i}", 20.0) for i in range(6)}
# Marker facing the camera: its z axis (out of the face) points back at the lens.
FACING = np.diag([1.0, -1.0, -1.0])


def _random_pose(rng: np.random.Generator, range_mm: float, tilt_deg: float) -> np.ndarray:
    R = g.rot_axis(rng.normal(size=3), math.radians(rng.uniform(0, tilt_deg))) @ FACING
    t = np.array([rng.uniform(-0.2, 0.2) * range_mm, rng.uniform(-0.15, 0.15) * range_mm, range_mm])
    return g.transform(R, t)


def test_position_error_below_1mm_at_100mm():
    renderer = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(seed=3))
    det = FiducialDetector(INTR, DetectorConfig(), MARKERS)
    rng = np.random.default_rng(7)
    errs, angs = [], []
    for k in range(30):
        T = _random_pose(rng, rng.uniform(90.0, 110.0), 35.0)
        obs = det.detect(renderer.render([MarkerView(k % 6, 20.0, T)], 0.23 * k))
        assert len(obs) == 1, f"frame {k}: {len(obs)} detections"
        o = obs[0]
        assert o.marker_id == k % 6 and o.object_id == f"obj{k % 6}"
        errs.append(float(np.linalg.norm(o.T_cam_marker[:3, 3] - T[:3, 3])))
        angs.append(math.degrees(g.angle_between(o.T_cam_marker[:3, 2], T[:3, 2])))
        assert o.reprojection_error_px < 0.5
    assert max(errs) <= 1.0, np.round(errs, 3)
    assert max(angs) <= 3.0, np.round(angs, 2)


def test_six_markers_in_one_frame_and_none_without_markers():
    renderer = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(seed=4))
    det = FiducialDetector(INTR, DetectorConfig(), MARKERS)
    views = [MarkerView(i, 20.0, g.transform(FACING, [(i % 3 - 1) * 45.0, (i // 3 - 0.5) * 45.0, 160.0]))
             for i in range(6)]
    obs = det.detect(renderer.render(views, 1.0))
    assert sorted(o.marker_id for o in obs) == list(range(6))
    for o in obs:
        truth = views[o.marker_id].T_cam_marker
        assert np.linalg.norm(o.T_cam_marker[:3, 3] - truth[:3, 3]) < 1.5
    # Empty scenes under every lighting phase: noise and background texture never make a marker.
    for k in range(20):
        assert det.detect(renderer.render([], 0.37 * k)) == []
    # A marker seen from behind is not drawn, so not detected.
    back = g.transform(np.eye(3), [0.0, 0.0, 100.0])
    assert det.detect(renderer.render([MarkerView(1, 20.0, back)], 0.0)) == []


def test_unknown_marker_ids_are_ignored():
    renderer = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams())
    det = FiducialDetector(INTR, DetectorConfig(), {0: MarkerConfig(0, "only", 20.0)})
    img = renderer.render([MarkerView(5, 20.0, g.transform(FACING, [0.0, 0.0, 100.0]))], 0.0)
    assert det.detect(img) == [] and det.unknown == 1


def test_base_frame_transform_matches_the_chain():
    model = load_model(ROOT / "configs/robot.toml")
    alpha = np.radians([10.0, 40.0, -5.0, 45.0])
    tip = m.fk(model, alpha)
    marker_base = tip @ model.camera @ g.transform(FACING, [3.0, -4.0, 100.0])
    T_cam = g.inv(tip @ model.camera) @ marker_base
    np.testing.assert_allclose(to_base(tip, model.camera, T_cam), marker_base, atol=1e-9)


def test_vision_markers_match_the_station():
    st = load_station(ROOT / "configs/station.toml")
    cfg = load_config(str(ROOT / "configs/vision.toml"))
    vis = {mk.id: (mk.object_id, mk.size_mm) for mk in cfg.vision.markers}
    assert vis == {mk.id: (mk.object, mk.size_mm) for mk in st.markers}


@pytest.mark.parametrize("range_mm", [150.0, 220.0])
def test_station_viewing_ranges_stay_accurate(range_mm: float):
    """The holder and rack markers are seen from 140-220 mm: still well under a millimetre."""
    renderer = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(seed=5))
    det = FiducialDetector(INTR, DetectorConfig(), {2: MarkerConfig(2, "tube_rack", 30.0)})
    rng = np.random.default_rng(int(range_mm))
    for k in range(5):
        T = _random_pose(rng, range_mm, 20.0)
        obs = det.detect(renderer.render([MarkerView(2, 30.0, T)], k * 0.5))
        assert len(obs) == 1
        assert np.linalg.norm(obs[0].T_cam_marker[:3, 3] - T[:3, 3]) < 1.0
