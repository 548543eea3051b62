"""Backend registries: the config's `type` picks the camera and the sensor board implementation."""

from __future__ import annotations

from collections.abc import Callable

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


def _type(cfg: object) -> str:
    return str(type(cfg).__struct_config__.tag)  # type: ignore[attr-defined]


def make_camera(cfg: CameraConfig, intr: Intrinsics, dictionary: str, ctx: BackendContext) -> Camera:
    kind = _type(cfg)
    if kind not in CAMERAS:
        raise ValueError(f"unknown camera type {kind!r}; known: {sorted(CAMERAS)}")
    return CAMERAS[kind](cfg, intr, dictionary, ctx)


def make_sensor(cfg: SensorConfig, ctx: BackendContext) -> ToolSensor:
    kind = _type(cfg)
    if kind not in SENSORS:
        raise ValueError(f"unknown sensor type {kind!r}; known: {sorted(SENSORS)}")
    return SENSORS[kind](cfg, ctx)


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
