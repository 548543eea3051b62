"""Pinhole rendering of ArUco markers for the simulated tip camera: perspective, lighting, blur and noise."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from .config import Intrinsics, RenderParams

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

MODULE_PX = 16  # texture resolution of the finest mip level, pixels per marker module
QUIET_MODULES = 1  # white border around the black square, in modules (detectors need it)
NEAR_MM = 15.0
BLACK, WHITE, TABLE = 0.06, 0.88, 0.45  # albedos


@dataclass(frozen=True)
class MarkerView:
    """A marker to draw: id, black-square edge (mm), pose in the camera frame (OpenCV axes)."""

    id: int
    size_mm: float
    T_cam_marker: FloatArray


def dictionary(name: str) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


class MarkerRenderer:
    """Renders BGR frames. Not thread-safe (one per camera thread)."""

    def __init__(self, intr: Intrinsics, dictionary_name: str, params: RenderParams) -> None:
        self.intr = intr
        self.params = params
        self.K = np.array([[intr.fx_px, 0, intr.cx_px], [0, intr.fy_px, intr.cy_px], [0, 0, 1]], dtype=np.float64)
        self.dist = np.asarray(intr.dist, dtype=np.float64)
        self._dict = dictionary(dictionary_name)
        self._bits = int(self._dict.markerSize) + 2  # data bits plus the black border, in modules
        self._tex: dict[int, list[npt.NDArray[np.float32]]] = {}
        self._rng = np.random.default_rng(params.seed)
        w, h = intr.width_px, intr.height_px
        # A table-like background: low-frequency albedo texture, fixed for the camera's lifetime.
        coarse = self._rng.normal(0.0, 1.0, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
        noise = np.asarray(cv2.resize(cv2.GaussianBlur(coarse, (0, 0), 2.0), (w, h), interpolation=cv2.INTER_CUBIC),
                           dtype=np.float32)
        self._background = np.clip(TABLE + 0.08 * noise / max(1e-6, float(noise.std())), 0.05, 0.95).astype(np.float32)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        self._xx, self._yy = (xx - w / 2) / w, (yy - h / 2) / h
        r2 = self._xx**2 + self._yy**2
        self._vignette = (1.0 - 0.35 * r2).astype(np.float32)
        # The light field is gain * (V + cos(ang) * VX + sin(ang) * VY), grey levels: its three terms once.
        self._v255 = (255.0 * self._vignette).astype(np.float32)
        self._vx255 = (255.0 * params.gradient * self._vignette * self._xx).astype(np.float32)
        self._vy255 = (255.0 * params.gradient * self._vignette * self._yy).astype(np.float32)
        self._light = np.empty((h, w), dtype=np.float32)
        # Sensor noise: a window at a random offset into a bank twice the frame's size, drawn once. Each
        # frame's noise is i.i.d. Gaussian per pixel and a pixel's noise changes from frame to frame; drawing
        # a fresh field every frame cost a quarter of the render.
        self._noise_bank = np.empty(2 * h * w, dtype=np.float32)
        if params.noise_sigma > 0:
            cv2.randn(self._noise_bank, np.float64(0.0), np.float64(params.noise_sigma))  # type: ignore[call-overload]

    # --- textures -------------------------------------------------------------------------------
    def _texture(self, marker_id: int, module_px: float) -> npt.NDArray[np.float32]:
        """The marker with its quiet zone, at the mip level just finer than the projected size."""
        levels = self._tex.get(marker_id)
        if levels is None:
            side = self._bits * MODULE_PX
            img = cv2.aruco.generateImageMarker(self._dict, marker_id, side, borderBits=1)
            q = QUIET_MODULES * MODULE_PX
            img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
            base = (BLACK + (WHITE - BLACK) * (img.astype(np.float32) / 255.0)).astype(np.float32)
            levels = [base]
            while levels[-1].shape[0] > 2 * (self._bits + 2 * QUIET_MODULES):
                levels.append(np.asarray(cv2.pyrDown(levels[-1]), dtype=np.float32))
            self._tex[marker_id] = levels
        k = int(np.clip(math.floor(math.log2(max(MODULE_PX / max(module_px, 1e-6), 1.0))), 0, len(levels) - 1))
        return levels[k]

    # --- rendering ------------------------------------------------------------------------------
    def render(self, markers: Sequence[MarkerView], t_s: float) -> Image:
        """One frame at time t_s (drives the slow lighting change); BGR uint8."""
        p = self.params
        img = self._background.copy()
        for mk in markers:
            self._draw(img, mk)
        # Illumination: slow sinusoidal gain, a per-frame flicker, a slowly turning gradient, vignetting.
        phase = 2 * math.pi * t_s / p.light_period_s
        gain = p.light_min + (p.light_max - p.light_min) * (0.5 + 0.5 * math.sin(phase))
        gain *= 1.0 + 0.02 * float(self._rng.standard_normal())
        ang = 0.3 * phase
        light = self._light
        cv2.addWeighted(self._vx255, gain * math.cos(ang), self._vy255, gain * math.sin(ang), 0.0, dst=light)
        cv2.scaleAdd(self._v255, gain, light, dst=light)
        img *= light
        if p.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma_px)
        if p.noise_sigma > 0:
            h, w = img.shape
            k = int(self._rng.integers(0, h * w))
            img += self._noise_bank[k:k + h * w].reshape(h, w)
        gray = np.clip(img, 0, 255).astype(np.uint8)
        return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)

    def _draw(self, img: npt.NDArray[np.float32], mk: MarkerView) -> None:
        T = np.asarray(mk.T_cam_marker, dtype=np.float64)
        centre, normal = T[:3, 3], T[:3, 2]
        if centre[2] <= NEAR_MM or float(normal @ centre) >= 0.0:
            return  # behind the camera, or seen from the back
        half = mk.size_mm / 2 * (self._bits + 2 * QUIET_MODULES) / self._bits
        corners = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
        pc = corners @ T[:3, :3].T + T[:3, 3]
        if np.any(pc[:, 2] <= NEAR_MM):
            return
        uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), self.K, self.dist)
        dst = uv.reshape(4, 2)
        h, w = img.shape
        x0, y0 = np.floor(dst.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return
        side_px = float(np.linalg.norm(dst[1] - dst[0]))
        tex = self._texture(mk.id, side_px / (self._bits + 2 * QUIET_MODULES))
        n = tex.shape[0]
        # Texel centres are at integers, so the texture's outer edges are at -0.5 and n - 0.5.
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(src, (dst - [x0, y0]).astype(np.float32))
        size = (x1 - x0, y1 - y0)
        warped = cv2.warpPerspective(tex, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                     borderValue=0)
        # Coverage of each pixel by the marker plate, for antialiased edges against the background.
        alpha = cv2.warpPerspective(np.ones_like(tex), H, size, flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        roi = img[y0:y1, x0:x1]
        roi *= 1.0 - alpha
        roi += warped
