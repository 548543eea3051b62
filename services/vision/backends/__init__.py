"""Backend registries: the config's `type` picks the camera and the sensor board implementation."""

from __future__ import annotations

from collections.abc import Callable

from services.common.registry import pick

from ..config import (
    CameraConfig,
    Intrinsics,
    OpenCvCameraConfig,
    SensorConfig,
    SerialSensorConfig,
    SimCameraConfig,
    SimSensorConfig,
)
from .base import Applied, BackendContext, Camera, CameraError, Frame, SensorError, ToolReading, ToolSensor


def _sim_camera(cfg: CameraConfig, intr: Intrinsics, dictionary: str, ctx: BackendContext) -> Camera:
    from .sim import SimCamera

    assert isinstance(cfg, SimCameraConfig)
    return SimCamera(cfg, intr, dictionary, ctx)


def _opencv_camera(cfg: CameraConfig, intr: Intrinsics, dictionary: str, ctx: BackendContext) -> Camera:
    from .opencv import OpenCvCamera

    assert isinstance(cfg, OpenCvCameraConfig)
    return OpenCvCamera(cfg, intr, ctx)


def _sim_sensor(cfg: SensorConfig, ctx: BackendContext) -> ToolSensor:
    from .sim import SimToolSensor

    assert isinstance(cfg, SimSensorConfig)
    return SimToolSensor(cfg, ctx)


def _serial_sensor(cfg: SensorConfig, ctx: BackendContext) -> ToolSensor:
    from .serial import SerialToolSensor

    assert isinstance(cfg, SerialSensorConfig)
    return SerialToolSensor(cfg, ctx)


CAMERAS: dict[str, Callable[[CameraConfig, Intrinsics, str, BackendContext], Camera]] = {
    "sim": _sim_camera,
    "opencv": _opencv_camera,
}
SENSORS: dict[str, Callable[[SensorConfig, BackendContext], ToolSensor]] = {
    "sim": _sim_sensor,
    "serial": _serial_sensor,
}


def make_camera(cfg: CameraConfig, intr: Intrinsics, dictionary: str, ctx: BackendContext) -> Camera:
    return pick(CAMERAS, cfg, "camera")(cfg, intr, dictionary, ctx)


def make_sensor(cfg: SensorConfig, ctx: BackendContext) -> ToolSensor:
    return pick(SENSORS, cfg, "sensor")(cfg, ctx)


__all__ = [
    "CAMERAS",
    "SENSORS",
    "Applied",
    "BackendContext",
    "Camera",
    "CameraError",
    "Frame",
    "SensorError",
    "ToolReading",
    "ToolSensor",
    "make_camera",
    "make_sensor",
]
