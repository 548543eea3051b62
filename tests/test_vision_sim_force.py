"""The tool head's sim sensor reads the simulator's load cell when it models one, else the true force."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from services.common.messages import encode
from services.interfaces.sim import BaseTruth, RobotTruth, ToolTruth, WorldState
from services.vision.backends.sim import SimToolSensor
from services.vision.config import SimSensorConfig

EYE = [float(v) for v in np.eye(4).reshape(-1)]


def _world(seq: int, force_n: float, sensor_force_n: float | None) -> bytes:
    robot = RobotTruth(motor_stamp_ns=0, motor_seq=0, alpha_model_rad=[0.0] * 4, alpha_true_rad=[0.0] * 4,
                       tip_pose_base=EYE, tip_pose_world=EYE, camera_pose_world=EYE, model_tip_error_mm=0.0)
    return encode(WorldState(
        stamp_ns=1_000 + seq, seq=seq, robot=robot,
        base=BaseTruth(station="home", pose_world=EYE, offset_mm=[0.0, 0.0, 0.0], moving=False),
        tool=ToolTruth(pump_on=False, vent_open=False, pressure_kpa=0.0, sealed=False, holding=None,
                       force_n=force_n, contact=None, sensor_force_n=sensor_force_n),
        swabs=[], markers=[], collisions=0, last_collision=None, events=[],
    ))


def _readings(worlds: list[bytes]) -> list[float]:
    sensor = SimToolSensor(SimSensorConfig(noise_n=0.0), SimpleNamespace())  # type: ignore[arg-type]
    out = []
    for w in worlds:
        sensor.feed._latest.append(w)
        r = sensor.read()
        assert r is not None
        out.append(r.force_n)
    return out


def test_reads_the_load_cell_when_modelled_else_the_true_force() -> None:
    assert _readings([_world(1, 0.8, None), _world(2, 0.8, 0.85), _world(3, 1.2, 1.1)]) == [0.8, 0.85, 1.1]


def test_same_noise_sequence_with_or_without_the_load_cell() -> None:
    """The noise draws are the same either way: a run without the sensor model reads what it read before."""
    a = SimToolSensor(SimSensorConfig(), SimpleNamespace())  # type: ignore[arg-type]
    b = SimToolSensor(SimSensorConfig(), SimpleNamespace())  # type: ignore[arg-type]
    a.feed._latest.append(_world(1, 0.5, None))
    b.feed._latest.append(_world(1, 0.0, 0.5))
    ra, rb = a.read(), b.read()
    assert ra is not None and rb is not None and ra.force_n == rb.force_n
