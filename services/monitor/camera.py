"""The tip camera in the scene: a pinhole on the tip (robot.toml), its image, and the detected markers drawn on it."""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import rerun as rr

from services.robot_model.robot import RobotModel

log = logging.getLogger(__name__)

# Children of the pinhole entity live in its 2D image space; the tip camera view shows this subtree.
CAMERA = "world/robot/tip/camera"
IMAGE = f"{CAMERA}/image"
DETECTIONS = f"{CAMERA}/detections"
FRUSTUM_MM = 30.0  # where the viewer draws the image plane in the 3D view


@dataclass(frozen=True)
class Intrinsics:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    marker_size_mm: dict[int, float] = field(default_factory=dict)

    def project(self, pts_camera: npt.ArrayLike) -> np.ndarray:
        """Pixels of camera-frame points (OpenCV: x right, y down, z along the optical axis), no distortion."""
        p = np.asarray(pts_camera, dtype=float).reshape(-1, 3)
        z = np.maximum(p[:, 2], 1e-6)
        return np.column_stack([self.fx_px * p[:, 0] / z + self.cx_px, self.fy_px * p[:, 1] / z + self.cy_px])


def load_intrinsics(path: str | Path | None) -> Intrinsics | None:
    """[vision.intrinsics] and the [[vision.markers]] sizes of the vision config; None when absent or unreadable."""
    if not path or not Path(path).is_file():
        return None
    try:
        vision = tomllib.loads(Path(path).read_text()).get("vision", {})
        k = vision["intrinsics"]
        sizes = {int(m["id"]): float(m["size_mm"]) for m in vision.get("markers", [])}
        return Intrinsics(int(k["width_px"]), int(k["height_px"]), float(k["fx_px"]), float(k["fy_px"]),
                          float(k["cx_px"]), float(k["cy_px"]), sizes)
    except (OSError, KeyError, TypeError, ValueError, tomllib.TOMLDecodeError) as exc:
        log.warning("monitor: no camera view: %s has no usable [vision.intrinsics] (%s)", path, exc)
        return None


def static_camera(rec: rr.RecordingStream, model: RobotModel, k: Intrinsics | None) -> None:
    """The camera's fixed pose on the tip and its pinhole (the image and detections are logged per frame)."""
    cam = model.camera
    rec.log(CAMERA, rr.Transform3D(translation=cam[:3, 3], mat3x3=cam[:3, :3]), static=True)
    if k is not None:
        rec.log(CAMERA, rr.Pinhole(focal_length=[k.fx_px, k.fy_px], principal_point=[k.cx_px, k.cy_px],
                                   width=k.width_px, height=k.height_px, camera_xyz=rr.ViewCoordinates.RDF,
                                   image_plane_distance=FRUSTUM_MM), static=True)


def marker_outlines(k: Intrinsics, poses_camera: list[np.ndarray], ids: list[int]) -> list[np.ndarray]:
    """Each marker's four corners in pixels (closed), from its pose in the camera frame and its size."""
    out = []
    for T, marker in zip(poses_camera, ids, strict=True):
        h = k.marker_size_mm.get(marker, 20.0) / 2
        corners = np.array([[-h, h, 0, 1], [h, h, 0, 1], [h, -h, 0, 1], [-h, -h, 0, 1], [-h, h, 0, 1]])
        out.append(k.project((corners @ T.T)[:, :3]))
    return out
