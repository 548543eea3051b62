"""The monitor at rest: noisy readings within their rest tolerance, a still camera, its session settings."""

from __future__ import annotations

import json
import tomllib
import types

import pytest
import rerun as rr
import tomli_w

from services.interfaces.motors import MotorStatus
from services.interfaces.toolhead import ForceReading, SuctionState
from services.monitor.camera import IMAGE
from services.monitor.config import MonitorConfig, MonitorParams, load_config, session_settings
from services.monitor.service import MonitorService

from .conftest import ROOT
from .test_monitor import jpeg, motor_state

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def service(tmp_path, **params: object) -> MonitorService:
    """A MonitorService on a real recording (an .rrd file) and no bus: its rest decisions, called directly."""
    cfg = MonitorConfig(monitor=MonitorParams(**params))  # type: ignore[arg-type]
    rec = rr.RecordingStream("cruciswab-test", recording_id="rest")
    rec.set_sinks(rr.FileSink(str(tmp_path / "rest.rrd")))
    sinks = types.SimpleNamespace(rec=rec, uri=None)
    return MonitorService(cfg, types.SimpleNamespace(), sinks)  # type: ignore[arg-type]


def force(i: int, n: float) -> ForceReading:
    return ForceReading(stamp_ns=T0 + i * 20 * MS, seq=i, force_n=n)


def test_noisy_force_within_its_tolerance_is_at_rest_a_larger_change_is_not(tmp_path):
    """Force readings with sensor noise (+-0.02 N, tolerance 0.05 N) are logged at rest_hz (1 Hz by their
    stamps); a reading 0.1 N away from the one last logged is logged at once, and so is the next move."""
    svc = service(tmp_path)
    noise = [0.0, 0.02, -0.02, 0.01, -0.015]
    logged = [i for i in range(100) if not svc._at_rest("tool/force", force(i, 0.3 + noise[i % 5]))]  # 2 s, 50 Hz
    assert logged == [0, 50]  # at 0 and 1.0 s
    assert not svc._at_rest("tool/force", force(100, 0.4))  # contact: logged at once
    assert svc._at_rest("tool/force", force(101, 0.42))  # within 0.05 N of 0.4
    assert not svc._at_rest("tool/force", force(102, 0.46))  # 0.06 N from the value last logged
    # Drift is measured from the value last logged, not the previous sample: it cannot creep past unseen.
    drift = [i for i in range(103, 110) if not svc._at_rest("tool/force", force(i, 0.46 + 0.02 * (i - 102)))]
    assert drift == [105, 108]


def test_suction_tolerates_pressure_noise_never_a_state_change(tmp_path):
    svc = service(tmp_path)

    def st(i: int, kpa: float, sealed: bool = False) -> SuctionState:
        return SuctionState(stamp_ns=T0 + i * 20 * MS, seq=i, pressure_kpa=kpa, sealed=sealed, pump_on=True,
                            vent_open=False)

    assert not svc._at_rest("tool/suction/state", st(0, -30.0))
    assert svc._at_rest("tool/suction/state", st(1, -30.3))
    assert not svc._at_rest("tool/suction/state", st(2, -30.3, sealed=True))  # the seal: at once


def test_without_a_tolerance_only_equal_content_is_at_rest(tmp_path):
    svc = service(tmp_path, rest_tolerance={})
    assert not svc._at_rest("tool/force", force(0, 0.3))
    assert not svc._at_rest("tool/force", force(1, 0.301))
    assert svc._at_rest("tool/force", force(2, 0.301))
    # Streams without a tolerance: exact equality but for stamps and counters, as before.
    a, b = motor_state(3, T0), motor_state(3, T0 + 10 * MS)
    b.seq = 99
    assert not svc._at_rest("motors/state", a) and svc._at_rest("motors/state", b)
    b.status = MotorStatus.FAULT
    assert not svc._at_rest("motors/state", b)


def frame(svc: MonitorService, payload: bytes, stamp_ns: int) -> None:
    """One camera frame through the monitor's camera path (its wall-clock ceiling set aside)."""
    svc.camera.append((payload, json.dumps({"stamp_ns": stamp_ns}).encode(), 0))
    svc._last_camera = -1e9
    svc._camera()


def test_a_still_scene_frame_is_logged_at_rest_hz_a_new_image_at_once(tmp_path):
    """The tool head sends a still scene's JPEG again under new stamps: logged at rest_hz (1 Hz), and any
    other image at once; the shutdown flush logs the last frame whatever it is."""
    svc = service(tmp_path)
    still, moved = jpeg(), jpeg()[:-2] + b"\x00\xff\xd9"
    for i in range(25):  # 2.4 s at 10 Hz
        frame(svc, still, T0 + i * 100 * MS)
    assert svc.logger.rows[IMAGE] == 3  # at 0, 1.0 and 2.0 s
    frame(svc, moved, T0 + 2500 * MS)
    assert svc.logger.rows[IMAGE] == 4
    frame(svc, still, T0 + 2600 * MS)  # a different image than the one last logged
    assert svc.logger.rows[IMAGE] == 5
    svc.camera.append((still, None, T0 + 2700 * MS))
    svc._camera(force=True)
    assert svc.logger.rows[IMAGE] == 6
    assert svc.rested == 22


def test_rest_tolerance_only_for_numeric_fields_of_state_streams(tmp_path):
    data = tomllib.loads((ROOT / "configs/monitor.toml").read_text())
    assert data["monitor"]["rest_tolerance"] == {"tool/force": {"force_n": 0.05},
                                                 "tool/suction/state": {"pressure_kpa": 0.5}}
    for bad, match in [({"task/events": {"reason": 1.0}}, "periodic state streams"),
                       ({"tool/suction/state": {"sealed": 1.0}}, r"no numeric field \['sealed'\]"),
                       ({"tool/force": {"force_mn": 1.0}}, r"no numeric field \['force_mn'\]")]:
        data["monitor"]["rest_tolerance"] = bad
        path = tmp_path / "bad.toml"
        path.write_text(tomli_w.dumps(data))
        with pytest.raises(ValueError, match=match):
            load_config(str(path))


def test_the_monitor_session_maps_no_shared_memory_unless_asked():
    """Zenoh shared memory off on the monitor's session (the router copies into the socket instead), the
    ingress thinning kept; `shared_memory = true` leaves Zenoh's default."""
    out = session_settings(MonitorParams(), "swab")
    assert out["transport/shared_memory/enabled"] == "false"
    assert "downsampling" in out
    assert "transport/shared_memory/enabled" not in session_settings(MonitorParams(shared_memory=True), "swab")
