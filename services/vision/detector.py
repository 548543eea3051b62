"""Fiducial localisation: ArucoDetector corners, solvePnP (IPPE_SQUARE) poses, base-frame transform."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from .config import DetectorConfig, Intrinsics, MarkerConfig
from .render import dictionary

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

_REFINE = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


@dataclass(frozen=True)
class Observation:
    marker_id: int
    object_id: str
    T_cam_marker: FloatArray  # 4x4, mm
    reprojection_error_px: float
    corners_px: FloatArray  # (4,2) TL, TR, BR, BL as detected


def gray_of(image: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """The grey channel the detector reads, from a BGR or an already grey frame."""
    return image if image.ndim == 2 else np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))


def square_points(size_mm: float) -> FloatArray:
    """Marker corners in the marker frame, in the order ArucoDetector and SOLVEPNP_IPPE_SQUARE use."""
    h = size_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float64)


class FiducialDetector:
    """Detects the configured markers in a frame and estimates each one's pose in the camera frame."""

    def __init__(self, intr: Intrinsics, cfg: DetectorConfig, markers: Mapping[int, MarkerConfig]) -> None:
        self.K = np.array([[intr.fx_px, 0, intr.cx_px], [0, intr.fy_px, intr.cy_px], [0, 0, 1]], dtype=np.float64)
        self.dist = np.asarray(intr.dist, dtype=np.float64)
        self.markers = dict(markers)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = _REFINE[cfg.refine]
        self._det = cv2.aruco.ArucoDetector(dictionary(cfg.dictionary), params)
        self.unknown = 0  # markers seen that are not in the configuration

    def detect(self, image: npt.NDArray[np.uint8]) -> list[Observation]:
        """Every configured marker in a BGR or grey frame."""
        return self.detect_in(gray_of(image), [(0, 0, image.shape[1], image.shape[0])])

    def detect_in(self, gray: npt.NDArray[np.uint8], rects: Sequence[tuple[int, int, int, int]]) -> list[Observation]:
        """The configured markers lying wholly inside any of `rects` (x0, y0, x1, y1; disjoint), in frame pixels.

        Each rectangle is searched as its own image and its corners moved back by its offset: the
        thresholds and the corner refinement are local, so a marker well inside a rectangle gets the same
        corners as in a full-frame search (to 1e-4 px; tests/test_vision_tracker.py).
        """
        out: list[Observation] = []
        for x0, y0, x1, y1 in rects:
            corners, ids, _ = self._det.detectMarkers(gray[y0:y1, x0:x1])
            if ids is None:
                continue
            for c, mid in zip(corners, ids.reshape(-1), strict=True):
                spec = self.markers.get(int(mid))
                if spec is None:
                    self.unknown += 1
                    continue
                obs = self._pose(c.reshape(4, 2).astype(np.float64) + np.array([x0, y0], dtype=np.float64), spec)
                if obs is not None:
                    out.append(obs)
        return out

    def _pose(self, img_pts: FloatArray, spec: MarkerConfig) -> Observation | None:
        obj = square_points(spec.size_mm)
        ok, rvec, tvec = cv2.solvePnP(obj, img_pts, self.K, self.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            return None
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, self.dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - img_pts) ** 2, axis=1))))
        T = np.eye(4)
        T[:3, :3], _ = cv2.Rodrigues(rvec)
        T[:3, 3] = tvec.reshape(3)
        if T[2, 3] <= 0:
            return None  # a mirror solution behind the camera
        return Observation(int(spec.id), spec.object_id, T, err, img_pts)


def to_base(tip_pose: FloatArray, camera_on_tip: FloatArray, T_cam_marker: FloatArray) -> FloatArray:
    """Marker pose in the robot base frame: base <- tip (kinematics state) <- camera (robot.toml) <- marker."""
    return np.asarray(tip_pose @ camera_on_tip @ T_cam_marker)
