"""The camera for Foxglove: its calibration (foxglove.CameraCalibration) and the detected markers drawn on it.

Read from the tool head's config (configs/vision.toml [vision.intrinsics] and [[vision.markers]]) as plain
TOML, since the recorder does not import the vision service. The markers are drawn as the outlines of their
squares, projected with the same pinhole and Brown-Conrady model as OpenCV's projectPoints.
"""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np

from services.interfaces.toolhead import Detections

from . import foxglove_msgs as fox

log = logging.getLogger(__name__)

GREEN = fox.Color(r=0.2, g=0.9, b=0.3, a=1.0)
LABEL_BG = fox.Color(r=0.0, g=0.0, b=0.0, a=0.6)
WHITE = fox.Color(r=1.0, g=1.0, b=1.0, a=1.0)
NONE = fox.Color(r=0.0, g=0.0, b=0.0, a=0.0)
LINE_LOOP = 2


class _Intrinsics(msgspec.Struct, kw_only=True):
    width_px: Annotated[int, msgspec.Meta(ge=16, le=8192)] = 640
    height_px: Annotated[int, msgspec.Meta(ge=16, le=8192)] = 480
    fx_px: Annotated[float, msgspec.Meta(gt=0.0)] = 600.0
    fy_px: Annotated[float, msgspec.Meta(gt=0.0)] = 600.0
    cx_px: float = 319.5
    cy_px: float = 239.5
    dist: Annotated[list[float], msgspec.Meta(min_length=5, max_length=5)] = msgspec.field(
        default_factory=lambda: [0.0] * 5)


class _Marker(msgspec.Struct):
    id: int
    size_mm: Annotated[float, msgspec.Meta(gt=0.0)]


class _Vision(msgspec.Struct):
    intrinsics: _Intrinsics = msgspec.field(default_factory=_Intrinsics)
    markers: list[_Marker] = msgspec.field(default_factory=list)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera (OpenCV convention) with k1 k2 p1 p2 k3 distortion, and the marker sizes by id."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]
    marker_size_mm: dict[int, float]

    def calibration(self, stamp_ns: int, frame_id: str) -> fox.CameraCalibration:
        K = [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
        return fox.CameraCalibration(
            timestamp=fox.Time.of_ns(stamp_ns), frame_id=frame_id, width=self.width, height=self.height,
            distortion_model="plumb_bob", D=list(self.dist), K=K, R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            P=[self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0])

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of camera-frame points (N, 3) in front of the camera."""
        p = np.asarray(pts_cam, dtype=np.float64)
        x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        k1, k2, p1, p2, k3 = self.dist
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack([self.fx * xd + self.cx, self.fy * yd + self.cy])

    def annotations(self, dets: Detections) -> fox.ImageAnnotations:
        """Each detected marker's outline and a label (object, id, range), stamped as its frame."""
        t = fox.Time.of_ns(dets.frame_stamp_ns)
        points, texts = [], []
        for d in dets.detections:
            half = self.marker_size_mm.get(d.marker_id, 20.0) / 2
            corners = np.array([[-half, half, 0, 1], [half, half, 0, 1], [half, -half, 0, 1], [-half, -half, 0, 1]])
            cam = (np.reshape(d.pose_camera, (4, 4)) @ corners.T).T[:, :3]
            if np.any(cam[:, 2] <= 1.0):  # at or behind the lens: nothing sensible to draw
                continue
            uv = np.clip(self.project(cam), -99_999.0, 99_999.0)
            points.append(fox.PointsAnnotation(
                timestamp=t, type=LINE_LOOP, points=[fox.Point2(x=float(u), y=float(v)) for u, v in uv],
                outline_color=GREEN, fill_color=NONE, thickness=2.0))
            texts.append(fox.TextAnnotation(
                timestamp=t, position=fox.Point2(x=float(uv[:, 0].min()), y=float(uv[:, 1].min()) - 4.0),
                text=f"{d.object_id} #{d.marker_id} {d.range_mm:.0f} mm", font_size=14.0, text_color=WHITE,
                background_color=LABEL_BG))
        return fox.ImageAnnotations(points=points, texts=texts)


def load_camera(path: str | Path) -> CameraModel | None:
    """The camera model of a tool-head config, or None (logged) when it cannot be read."""
    try:
        raw = tomllib.loads(Path(path).read_text())
        v = msgspec.convert(raw.get("vision", {}), _Vision, strict=False)
    except (OSError, tomllib.TOMLDecodeError, msgspec.ValidationError) as exc:
        log.warning("foxglove: no camera calibration or detection overlay (%s: %s)", path, exc)
        return None
    i = v.intrinsics
    d = tuple(float(x) for x in i.dist)
    return CameraModel(i.width_px, i.height_px, i.fx_px, i.fy_px, i.cx_px, i.cy_px, (d[0], d[1], d[2], d[3], d[4]),
                       {m.id: m.size_mm for m in v.markers})


__all__ = ["CameraModel", "load_camera"]
