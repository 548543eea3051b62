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
Texture = tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]  # albedo, coverage (ones)

MODULE_PX = 16  # texture resolution of the finest mip level, pixels per marker module
QUIET_MODULES = 1  # white border around the black square, in modules (detectors need it)
NEAR_MM = 15.0
BLACK, WHITE, TABLE = 0.06, 0.88, 0.45  # albedos
FIXED = 64  # fixed-point steps per grey level of the full-frame sums (int16: up to 511 grey levels)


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
        # Without distortion a projection is two multiplications: cv2.projectPoints costs more than that.
        self._pinhole = not np.any(self.dist)
        self._f, self._c = np.array([intr.fx_px, intr.fy_px]), np.array([intr.cx_px, intr.cy_px])
        self._dict = dictionary(dictionary_name)
        self._bits = int(self._dict.markerSize) + 2  # data bits plus the black border, in modules
        self._tex: dict[int, list[Texture]] = {}
        self._rng = np.random.default_rng(params.seed)
        w, h = intr.width_px, intr.height_px
        # A table-like background: low-frequency albedo texture, fixed for the camera's lifetime.
        coarse = self._rng.normal(0.0, 1.0, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
        noise = np.asarray(cv2.resize(cv2.GaussianBlur(coarse, (0, 0), 2.0), (w, h), interpolation=cv2.INTER_CUBIC),
                           dtype=np.float32)
        self._background = np.clip(TABLE + 0.08 * noise / max(1e-6, float(noise.std())), 0.05, 0.95).astype(np.float32)
        # Coordinates and vignetting only to make the light terms: not kept (2.4 MB a 640x480 frame each).
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        xx, yy = (xx - w / 2) / w, (yy - h / 2) / h
        vignette = (1.0 - 0.35 * (xx**2 + yy**2)).astype(np.float32)
        # The light field is gain * (V + cos(ang) * VX + sin(ang) * VY), grey levels: its three terms once.
        self._v255 = (255.0 * vignette).astype(np.float32)
        self._vx255 = (255.0 * params.gradient * vignette * xx).astype(np.float32)
        self._vy255 = (255.0 * params.gradient * vignette * yy).astype(np.float32)
        del xx, yy, vignette
        # The blurred background under each light term: blur and light commute on smooth fields, so the lit
        # background of a frame is gain * (BV + cos(ang) * BVX + sin(ang) * BVY).
        sharp = self._background
        blurred = cv2.GaussianBlur(sharp, (0, 0), params.blur_sigma_px) if params.blur_sigma_px > 0 else sharp
        # The full-frame sums are in 1/FIXED grey levels as int16 (a frame's passes move half the memory
        # of float32 and cost 2.5x less; the rounding is under 1/100 of a grey level).
        self._bv, self._bvx, self._bvy = (np.asarray(np.rint(blurred * t * FIXED), dtype=np.int16)
                                          for t in (self._v255, self._vx255, self._vy255))
        # Context a marker patch needs around it for its blur to equal the full frame's (kernel radius).
        self._pad = math.ceil(4.0 * params.blur_sigma_px) + 1
        self._lit = np.empty((h, w), dtype=np.int16)
        # Sensor noise: a window at a random offset into a bank twice the frame's size, drawn once. Each
        # frame's noise is i.i.d. Gaussian per pixel and a pixel's noise changes from frame to frame; drawing
        # a fresh field every frame cost a quarter of the render.
        bank = np.zeros(2 * h * w if params.noise_sigma > 0 else 1, dtype=np.float32)
        if params.noise_sigma > 0:
            cv2.randn(bank, np.float64(0.0), np.float64(params.noise_sigma * FIXED))  # type: ignore[call-overload]
        self._noise_bank = np.asarray(np.rint(bank, out=bank), dtype=np.int16)
        del bank

    # --- textures -------------------------------------------------------------------------------
    def _texture(self, marker_id: int, module_px: float) -> Texture:
        """The marker with its quiet zone, at the mip level just finer than the projected size."""
        levels = self._tex.get(marker_id)
        if levels is None:
            side = self._bits * MODULE_PX
            img = cv2.aruco.generateImageMarker(self._dict, marker_id, side, borderBits=1)
            q = QUIET_MODULES * MODULE_PX
            img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
            base = (BLACK + (WHITE - BLACK) * (img.astype(np.float32) / 255.0)).astype(np.float32)
            grey = [base]
            while grey[-1].shape[0] > 2 * (self._bits + 2 * QUIET_MODULES):
                grey.append(np.asarray(cv2.pyrDown(grey[-1]), dtype=np.float32))
            # Albedo and plate coverage (all ones) per level: two one-channel warps cost a seventh of one
            # two-channel warp (OpenCV vectorises the one-channel float case only).
            levels = [(t, np.ones_like(t)) for t in grey]
            self._tex[marker_id] = levels
        k = int(np.clip(math.floor(math.log2(max(MODULE_PX / max(module_px, 1e-6), 1.0))), 0, len(levels) - 1))
        return levels[k]

    # --- rendering ------------------------------------------------------------------------------
    def render(self, markers: Sequence[MarkerView], t_s: float) -> Image:
        """One frame at time t_s (drives the slow lighting change); BGR uint8 (grey in all three channels)."""
        return np.asarray(cv2.cvtColor(self.render_gray(markers, t_s), cv2.COLOR_GRAY2BGR), dtype=np.uint8)

    def render_gray(self, markers: Sequence[MarkerView], t_s: float) -> npt.NDArray[np.uint8]:
        """One frame at time t_s as a single grey channel (what the detector reads); uint8.

        The image is blur(background and markers * light) + noise. The light field is smooth, so it is
        applied after the blur (the difference is under 0.1 grey level), and the blurred, lit background's
        three light terms are computed once: a frame costs two full-frame passes for the light, one for the
        noise and the conversion, and the markers are composited and blurred in their own patches only.
        """
        p = self.params
        # Illumination: slow sinusoidal gain, a per-frame flicker, a slowly turning gradient, vignetting.
        phase = 2 * math.pi * t_s / p.light_period_s
        gain = p.light_min + (p.light_max - p.light_min) * (0.5 + 0.5 * math.sin(phase))
        gain *= 1.0 + 0.02 * float(self._rng.standard_normal())
        ang = 0.3 * phase
        gc, gs = gain * math.cos(ang), gain * math.sin(ang)
        lit = self._lit
        cv2.addWeighted(self._bvx, gc, self._bvy, gs, 0.0, dst=lit)
        cv2.scaleAdd(self._bv, gain, lit, dst=lit)
        placed = [pl for pl in (self._place(mk) for mk in markers) if pl is not None]
        h, w = lit.shape
        for x0, y0, x1, y1 in merged([pad(pl.rect, self._pad, w, h) for pl in placed]):
            # The patch with the blur's context around it, so its inner part equals a full-frame blur.
            X0, Y0, X1, Y1 = pad((x0, y0, x1, y1), self._pad, w, h)
            patch = self._background[Y0:Y1, X0:X1].copy()
            for pl in placed:
                self._paint(patch, X0, Y0, pl)
            if p.blur_sigma_px > 0:
                patch = cv2.GaussianBlur(patch, (0, 0), p.blur_sigma_px)
            light = cv2.addWeighted(self._vx255[y0:y1, x0:x1], gc, self._vy255[y0:y1, x0:x1], gs, 0.0)
            cv2.scaleAdd(self._v255[y0:y1, x0:x1], gain, light, dst=light)
            lit[y0:y1, x0:x1] = cv2.multiply(patch[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0], light, scale=FIXED,
                                             dtype=cv2.CV_16S)
        # Saturated to 0..255; the -0.5 makes the rounding conversion truncate, as np.clip + astype did.
        if p.noise_sigma > 0:
            k = int(self._rng.integers(0, h * w))
            noise = self._noise_bank[k:k + h * w].reshape(h, w)
            out = cv2.addWeighted(lit, 1.0 / FIXED, noise, 1.0 / FIXED, -0.5, dtype=cv2.CV_8U)
        else:
            out = cv2.addWeighted(lit, 1.0 / FIXED, lit, 0.0, -0.5, dtype=cv2.CV_8U)
        return np.asarray(out, dtype=np.uint8)

    def _place(self, mk: MarkerView) -> Placement | None:
        """Where a marker lands in the frame (its bounding rectangle, corners and mip level), or None."""
        T = np.asarray(mk.T_cam_marker, dtype=np.float64)
        centre, normal = T[:3, 3], T[:3, 2]
        if centre[2] <= NEAR_MM or float(normal @ centre) >= 0.0:
            return None  # behind the camera, or seen from the back
        half = mk.size_mm / 2 * (self._bits + 2 * QUIET_MODULES) / self._bits
        corners = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
        pc = corners @ T[:3, :3].T + T[:3, 3]
        if np.any(pc[:, 2] <= NEAR_MM):
            return None
        if self._pinhole:
            dst = pc[:, :2] / pc[:, 2:] * self._f + self._c
        else:
            uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), self.K, self.dist)
            dst = np.asarray(uv.reshape(4, 2), dtype=np.float64)
        h, w = self._background.shape
        x0, y0 = np.floor(dst.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 2
        x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), w), min(int(y1), h)
        if x1 <= x0 or y1 <= y0:
            return None
        side_px = float(np.linalg.norm(dst[1] - dst[0]))
        return Placement((x0, y0, x1, y1), dst, self._texture(mk.id, side_px / (self._bits + 2 * QUIET_MODULES)))

    def _paint(self, patch: npt.NDArray[np.float32], ox: int, oy: int, pl: Placement) -> None:
        """Composites a placed marker into `patch`, whose top-left pixel is (ox, oy) in the frame."""
        ph, pw = patch.shape
        x0, y0, x1, y1 = max(pl.rect[0], ox), max(pl.rect[1], oy), min(pl.rect[2], ox + pw), min(pl.rect[3], oy + ph)
        if x1 <= x0 or y1 <= y0:
            return
        tex = pl.tex
        n = tex[0].shape[0]
        # Texel centres are at integers, so the texture's outer edges are at -0.5 and n - 0.5.
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(src, (pl.corners - [x0, y0]).astype(np.float32))
        size = (x1 - x0, y1 - y0)
        # Albedo and coverage of each pixel by the marker plate (antialiased edges against the background).
        warped, alpha = (cv2.warpPerspective(t, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                             borderValue=0) for t in tex)
        roi = patch[y0 - oy:y1 - oy, x0 - ox:x1 - ox]
        roi *= 1.0 - alpha
        roi += warped


Rect = tuple[int, int, int, int]  # x0, y0, x1, y1: pixel columns x0..x1-1, rows y0..y1-1


@dataclass(frozen=True)
class Placement:
    rect: Rect
    corners: FloatArray  # (4,2) the plate's projected corners, pixels
    tex: Texture


def pad(r: Rect, by: int, w: int, h: int) -> Rect:
    """`r` grown by `by` pixels on every side, clipped to a w x h frame."""
    return max(r[0] - by, 0), max(r[1] - by, 0), min(r[2] + by, w), min(r[3] + by, h)


def merged(rects: Sequence[Rect]) -> list[Rect]:
    """Rectangles with every overlapping pair replaced by their union, until none overlap."""
    out = list(rects)
    i = 0
    while i < len(out):
        a = out[i]
        for j in range(i + 1, len(out)):
            b = out[j]
            if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                del out[j]
                i = 0  # the union may now overlap one already looked at
                break
        else:
            i += 1
    return out
