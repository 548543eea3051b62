"""`cv2.VideoCapture` camera: a device index or a video file / URL."""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from ..config import Intrinsics, OpenCvCameraConfig
from .base import BackendContext, Camera, CameraError, Frame

log = logging.getLogger(__name__)


class OpenCvCamera(Camera):
    def __init__(self, cfg: OpenCvCameraConfig, intr: Intrinsics, ctx: BackendContext) -> None:
        self.cfg = cfg
        self.intr = intr
        self.clock = ctx.clock
        self._cap: cv2.VideoCapture | None = None
        self._device = cfg.source.isdigit()
        self._period_s = 0.0
        self._due = 0.0
        self._seq = 0

    def connect(self) -> None:
        src: int | str = int(self.cfg.source) if self._device else self.cfg.source
        cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"cannot open video source {self.cfg.source!r}")
        self._cap = cap
        if not self._device:
            fps = self.cfg.fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
            # A file decodes as fast as it is read: pace it to its frame rate like a live camera.
            self._period_s = 1.0 / fps
        self._due = time.monotonic()
        log.info("opened video source %r", self.cfg.source)

    def disconnect(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def read(self) -> Frame | None:
        if self._cap is None:
            raise CameraError(f"video source {self.cfg.source!r} is not open")
        now = time.monotonic()
        if now < self._due:
            return None
        self._due = max(self._due + self._period_s, now - self._period_s)
        ok, img = self._cap.read()
        if not ok and not self._device and self.cfg.loop:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = self._cap.read()
        if not ok or img is None:
            what = f"end of video file after {self._seq} frames" if not self._device else "no frame from the device"
            raise CameraError(f"{self.cfg.source!r}: {what}")
        h, w = img.shape[:2]
        if (w, h) != (self.intr.width_px, self.intr.height_px):
            raise CameraError(f"{self.cfg.source!r}: frame is {w}x{h}, the intrinsics are for "
                              f"{self.intr.width_px}x{self.intr.height_px}")
        self._seq += 1
        return Frame(image=np.asarray(img, dtype=np.uint8), stamp_ns=self.clock.now_ns(), seq=self._seq)
