"""The renderer's cheaper image formation against the straightforward one it replaced (kept here as reference)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from services.station import geometry as g
from services.vision.config import Intrinsics, RenderParams
from services.vision.render import MarkerRenderer, MarkerView, merged

INTR = Intrinsics()
FACING = np.diag([1.0, -1.0, -1.0])


def _reference(r: MarkerRenderer, markers: list[MarkerView], t_s: float) -> np.ndarray:
    """The previous formation, step by step: composite, light the whole frame, blur it, truncate to grey."""
    p = r.params
    img = r._background.copy()
    for mk in markers:
        pl = r._place(mk)
        if pl is not None:
            r._paint(img, 0, 0, pl)
    phase = 2 * math.pi * t_s / p.light_period_s
    gain = p.light_min + (p.light_max - p.light_min) * (0.5 + 0.5 * math.sin(phase))
    gain *= 1.0 + 0.02 * float(r._rng.standard_normal())
    ang = 0.3 * phase
    light = gain * (r._v255 + math.cos(ang) * r._vx255 + math.sin(ang) * r._vy255)
    img = img * light
    if p.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma_px)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_frames_equal_the_reference_formation_within_one_grey_level():
    params = RenderParams(noise_sigma=0.0)
    new, ref = MarkerRenderer(INTR, "DICT_4X4_50", params), MarkerRenderer(INTR, "DICT_4X4_50", params)
    rng = np.random.default_rng(3)
    for k in range(30):
        # Up to four markers, overlapping ones and ones cut by the frame's edge among them.
        views = [MarkerView(i, 24.0, g.transform(g.rot_axis(rng.normal(size=3), 0.6) @ FACING,
                                                 [rng.uniform(-90, 90), rng.uniform(-70, 70), rng.uniform(40, 300)]))
                 for i in range(k % 5)]
        a, b = new.render_gray(views, 0.1 * k), _reference(ref, views, 0.1 * k)
        assert a.shape == (480, 640) and a.dtype == np.uint8
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1, k
    bgr = new.render(views, 3.0)
    assert bgr.shape == (480, 640, 3) and (bgr[..., 0] == bgr[..., 2]).all()


def test_sensor_noise_is_per_pixel_and_changes_every_frame():
    views = [MarkerView(0, 24.0, g.transform(FACING, [0.0, 0.0, 120.0]))]
    noisy = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(noise_sigma=2.0))

    def noise() -> np.ndarray:
        # A noise-free twin at the same point of the same random sequence: the same lighting flicker.
        quiet = MarkerRenderer(INTR, "DICT_4X4_50", RenderParams(noise_sigma=0.0))
        quiet._rng = np.random.Generator(type(noisy._rng.bit_generator)())
        quiet._rng.bit_generator.state = noisy._rng.bit_generator.state
        return noisy.render_gray(views, 1.0).astype(float) - quiet.render_gray(views, 1.0)

    d1, d2 = noise(), noise()
    for d in (d1, d2):
        assert 1.7 < d.std() < 2.3
    assert abs(np.corrcoef(d1.ravel(), d2.ravel())[0, 1]) < 0.05


def test_merged_rectangles_do_not_overlap_and_cover_the_inputs():
    rects = [(0, 0, 10, 10), (20, 0, 30, 10), (5, 5, 25, 8), (100, 100, 110, 110)]
    out = merged(rects)
    assert sorted(out) == [(0, 0, 30, 10), (100, 100, 110, 110)]
