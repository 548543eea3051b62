"""The Rerun recording read back with RrdReader: each event once, few chunks, the robot's body, the camera."""

from __future__ import annotations

import collections
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import rerun as rr
from rerun.chunk import RrdReader

from services.common.messages import encode
from services.interfaces.sim import BaseTruth, MarkerPose, RobotTruth, SwabStatus, SwabTruth, ToolTruth, WorldState
from services.interfaces.toolhead import Detection, Detections, SuctionState
from services.monitor.body import body, load_view, swab_held
from services.monitor.camera import CAMERA, DETECTIONS, IMAGE
from services.monitor.config import MonitorParams
from services.monitor.handlers import MonitorLogger
from services.monitor.layout import static_scene
from services.monitor.screenshot import cut
from services.monitor.sinks import Sinks, compact, viewer_executable
from services.monitor.tool_handlers import new_events
from services.robot_model import model as m

from .conftest import ROOT
from .test_monitor import jpeg, kin_state, motor_state

VIEW = load_view(ROOT / "configs/robot.toml", ROOT / "configs/vision.toml")
EYE = np.eye(4).reshape(-1).tolist()


def chunks(path: Path) -> dict[str, list[rr.chunk.Chunk]]:
    out: dict[str, list[rr.chunk.Chunk]] = collections.defaultdict(list)
    for c in RrdReader(path).stream().to_chunks():
        out[str(c.entity_path).lstrip("/")].append(c)
    return out


def rows(path: Path) -> dict[str, int]:
    return {k: sum(c.num_rows for c in v) for k, v in chunks(path).items()}


def column(path: Path, entity: str, component: str) -> list:
    values = []
    for c in chunks(path)[entity]:
        batch = c.to_record_batch()
        if component in batch.schema.names:
            values += batch.column(component).to_pylist()
    return values


def world(seq: int, events: list[str], swab_z: float = 0.0) -> WorldState:
    swab_pose = np.eye(4)
    swab_pose[2, 3] = swab_z
    robot = RobotTruth(motor_stamp_ns=0, motor_seq=0, alpha_model_rad=[0.0] * 4, alpha_true_rad=[0.0] * 4,
                       tip_pose_base=EYE, tip_pose_world=EYE, camera_pose_world=EYE, model_tip_error_mm=0.0)
    swab = SwabTruth(id="s1", status=SwabStatus.IN_HOLDER, pose_world=swab_pose.reshape(-1).tolist(), length_mm=150.0,
                     broken=False, head=None, tube=None, insertion_mm=0.0, bend_deg=0.0, sampled=False,
                     sample_contact_s=0.0, peak_force_n=0.0)
    return WorldState(
        stamp_ns=1_000 + seq, seq=seq, robot=robot,
        base=BaseTruth(station="home", pose_world=EYE, offset_mm=[0.0, 0.0, 0.0], moving=False),
        tool=ToolTruth(pump_on=False, vent_open=False, pressure_kpa=0.0, sealed=False, holding=None, force_n=0.0,
                       contact=None),
        swabs=[swab], markers=[MarkerPose(id=0, object="swab_holder", size_mm=24.0, pose_world=EYE)],
        collisions=0, last_collision=None, events=events,
    )


def test_new_events_of_a_rolling_list():
    assert new_events([], ["a"]) == ["a"]
    assert new_events(["a"], ["a"]) == []
    assert new_events(["a", "a"], ["a", "a", "a"]) == ["a"]  # a repeated line is a new event
    assert new_events(["x", "a", "b"], ["a", "b", "c"]) == ["c"]  # the oldest dropped, one appended
    assert new_events(["a", "b"], ["b", "a"]) == ["a"]
    assert new_events(["a", "b"], ["c", "d"]) == ["c", "d"]  # the whole list turned over


def test_each_sim_event_once_and_still_objects_once(tmp_path):
    """The simulator republishes its last 32 events with every world state: each is logged once."""
    path = tmp_path / "events.rrd"
    rec = rr.RecordingStream("cruciswab-test", recording_id="events")
    rec.set_sinks(rr.FileSink(str(path)))
    lg = MonitorLogger(rec, VIEW)
    produced: list[str] = []
    rolling: list[str] = []
    for i in range(400):
        if i % 7 == 0:  # every 7th world state brings one event; the same text comes back now and then
            text = "collision: rack" if i % 21 == 0 else f"event {i}"
            produced.append(text)
            rolling = [*rolling, text][-32:]
        assert lg.log_sample("sim/world", encode(world(i, list(rolling), swab_z=0.0 if i < 200 else 5.0)), i)
    rec.flush()
    rec.disconnect()
    assert [t for (t,) in column(path, "sim/events", "TextLog:text")] == produced
    r = rows(path)
    assert r["world/sim/markers"] == 1  # never moved
    assert r["world/sim/swabs"] == 2  # moved once
    assert r["world/robot"] == 400  # the base pose is a transform stream: logged every sample


def test_the_robot_body_has_the_sheets_real_size():
    """Boxes along each section's arc: thickness and width from the config, lengths summing to the arc."""
    p = VIEW.body
    alpha = np.radians([30.0, -40.0, 50.0, 20.0])
    b = body(VIEW.model, p, alpha)
    assert len(b.sheets) == 4
    for i, sheet in enumerate(b.sheets):
        assert sheet.centers.shape == (p.segments_per_section, 3)
        np.testing.assert_allclose(sheet.half_sizes[:, 0], p.sheet_thickness_mm[i] / 2)
        np.testing.assert_allclose(sheet.half_sizes[:, 1], p.sheet_width_mm / 2)
        chord_sum = 2 * sheet.half_sizes[:, 2].sum()
        assert 0.99 * VIEW.model.S[i] < chord_sum <= VIEW.model.S[i] + 1e-9  # chords of a 50 mm arc
    np.testing.assert_allclose(b.section_ends, np.array(m.section_frames(VIEW.model, alpha)), atol=1e-9)
    # Section 1's sheet width (box y) lies along the base y axis, its bending axis: the paper puts it along
    # gravity, and the station mounts the base with y down. Section 2's is 90 deg round (cruciform).
    np.testing.assert_allclose(rotation(b.sheets[0].quats[0])[:, 1], [0.0, 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(rotation(b.sheets[1].quats[0]) @ [0, 1, 0], b.section_ends[0][:3, :3] @ [-1, 0, 0],
                               atol=1e-9)
    assert p.sheet_thickness_mm == [0.3, 0.3, 0.3, 0.2]


def rotation(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_swab_held_from_the_kinematics_tool_point():
    alpha = np.zeros(4)
    tip = m.fk(VIEW.model, alpha)
    assert swab_held(VIEW.model, tip, m.tool_pose(VIEW.model, alpha, True))
    assert not swab_held(VIEW.model, tip, m.tool_pose(VIEW.model, alpha, False))


def test_recording_has_body_camera_detections_and_few_chunks(tmp_path):
    """Through the monitor's own sinks: the body, swab, camera image and outlines; chunks merged on close."""
    out = tmp_path / "scene.rrd"
    p = MonitorParams(save=str(out), recording_id="scene")
    sinks = Sinks(p)
    static_scene(sinks.rec, ROOT / "configs/station.toml", VIEW)
    lg = MonitorLogger(sinks.rec)
    n = 300
    t0 = 1_700_000_000_000_000_000
    frame = jpeg()
    for i in range(n):
        stamp = t0 + i * 10_000_000
        lg.log_sample("kinematics/state", encode(kin_state(i, stamp)), stamp)  # the swab is held from i = 30
        lg.log_sample("motors/state", encode(motor_state(i, stamp)), stamp)
        if i % 10 == 0:
            lg.log_sample("tool/camera/frame", frame, stamp)
            marker = np.eye(4)
            marker[:3, 3] = [5.0, -3.0, 120.0]  # 120 mm ahead of the camera
            det = Detection(object_id="swab_holder", marker_id=0, pose_base=EYE,
                            pose_camera=marker.reshape(-1).tolist(), reprojection_error_px=0.3, range_mm=120.0)
            lg.log_sample("tool/detections", encode(Detections(
                stamp_ns=stamp, seq=i, frame_stamp_ns=stamp, frame_seq=i, tip_stamp_ns=stamp, camera="tip",
                detections=[det])), stamp)
    sinks.close()

    r = rows(out)
    drawn = len(range(0, n, 7))  # states 10 ms apart, the body at most 15 Hz: every 7th
    assert r["world/robot/sheets"] == drawn and r["world/robot/connectors"] == drawn
    assert r["world/robot/tip"] == n + 1  # + the static axes: the tip frame keeps the full rate
    seg = VIEW.body.segments_per_section
    halves = np.array(column(out, "world/robot/sheets", "Boxes3D:half_sizes")[0])
    assert halves.shape == (4 * seg, 3)
    np.testing.assert_allclose(halves[:3 * seg, :2], [[0.15, 10.0]] * 3 * seg, atol=1e-6)  # 0.3 x 20 mm
    np.testing.assert_allclose(halves[3 * seg:, :2], [[0.1, 10.0]] * seg, atol=1e-6)  # 0.2 mm tip sheet
    assert column(out, "world/robot/sheets", "Boxes3D:labels")[0] == [f"s{i}" for i in (1, 2, 3, 4) for _ in range(seg)]
    assert r["world/robot/tip/swab"] == 1  # picked up once (kin_state holds it from N // 2 = 30)
    assert r["world/robot/base"] == 1 and r["world/robot/tip/cup"] == 1
    assert "world/robot/backbone" not in r
    # The camera: a pinhole on the tip, the image under it, the markers outlined in its pixels.
    assert column(out, CAMERA, "Pinhole:resolution") == [[[640.0, 480.0]]]
    assert r[IMAGE] == n // 10
    strips = column(out, DETECTIONS, "LineStrips2D:strips")
    assert len(strips) == n // 10
    corners = np.array(strips[0][0])
    assert corners.shape == (5, 2)
    centre = corners[:4].mean(axis=0)
    np.testing.assert_allclose(centre, [319.5 + 600 * 5 / 120, 239.5 - 600 * 3 / 120], atol=1e-3)
    np.testing.assert_allclose(np.ptp(corners[:, 0]), 600 * 24 / 120, atol=1e-3)  # 24 mm marker at 120 mm
    assert column(out, DETECTIONS, "LineStrips2D:labels") == [["swab_holder #0"]] * (n // 10)
    # Only the key objects show their labels.
    def flags(e: str) -> set[bool]:
        return {v for a in ("Boxes3D", "Points3D", "LineStrips3D", "Cylinders3D")
                for row in column(out, e, f"{a}:show_labels") for v in row or []}

    assert not any(True in flags(e) for e in r)  # nothing forces a label on
    hidden = {e for e in r if False in flags(e)}
    assert {"world/robot/sheets", "world/station/stage_poses", "world/station/markers/0",
            "world/station/rack/tubes"} <= hidden
    assert not {"world/station/holder", "world/station/rack", "world/station/patient"} & hidden

    # Chunks merged: about one chunk per entity and timeline kind, not one per sample or per tick.
    total_rows = sum(r.values())
    n_chunks = sum(len(v) for v in chunks(out).values())
    assert n_chunks <= len(r) + 10, (n_chunks, len(r))
    assert total_rows > 10 * n_chunks


def test_the_swab_is_drawn_while_the_cup_holds_one(tmp_path):
    path = tmp_path / "swab.rrd"
    rec = rr.RecordingStream("cruciswab-test", recording_id="swab")
    rec.set_sinks(rr.FileSink(str(path)))
    lg = MonitorLogger(rec, VIEW)
    for i, sealed in enumerate([False, True, True, False, False]):
        lg.log_sample("tool/suction/state", encode(SuctionState(stamp_ns=1 + i, seq=i, pressure_kpa=-40.0 * sealed,
                                                                sealed=sealed, pump_on=sealed, vent_open=False)), 1)
    rec.flush()
    rec.disconnect()
    c = chunks(path)["world/robot/tip/swab"]
    assert sum(x.num_rows for x in c) == 2  # drawn when sealed, cleared when let go
    lengths = column(path, "world/robot/tip/swab", "Cylinders3D:lengths")
    assert [v for v in lengths if v] and abs(sum(lengths[0]) - VIEW.model.swab_mm) < 1e-6


def test_rrd_stats_finds_nothing_to_optimise(tmp_path):
    """`rerun rrd stats` on what the monitor writes: no 'unoptimized' warning (it was ~200x over the bound)."""
    out = tmp_path / "stats.rrd"
    sinks = Sinks(MonitorParams(save=str(out), recording_id="stats"))
    static_scene(sinks.rec, ROOT / "configs/station.toml", VIEW)
    lg = MonitorLogger(sinks.rec)
    for i in range(500):
        stamp = 1_700_000_000_000_000_000 + i * 10_000_000
        lg.log_sample("kinematics/state", encode(kin_state(i, stamp)), stamp)
        lg.log_sample("motors/state", encode(motor_state(i, stamp)), stamp)
    sinks.close()
    exe = viewer_executable("")
    assert exe is not None
    done = subprocess.run([exe, "rrd", "stats", str(out)], capture_output=True, text=True, timeout=120, check=True)
    text = done.stdout + done.stderr
    assert "Optimization check" in text and "unoptimized" not in text, text[-800:]


def test_a_failed_compaction_keeps_the_file(tmp_path):
    path = tmp_path / "keep.rrd"
    path.write_bytes(b"not an rrd")
    assert not compact(path, viewer_executable(""))
    assert path.read_bytes() == b"not an rrd" and sorted(p.name for p in tmp_path.iterdir()) == ["keep.rrd"]
    assert not compact(path, None)


def test_the_monitor_does_not_serve_on_the_viewers_port():
    """A viewer opens its own server on 9876 and, finding it taken, hands its URL over instead of opening."""
    toml = tomllib.loads((ROOT / "configs/monitor.toml").read_text())
    assert MonitorParams().grpc_port == toml["monitor"]["grpc_port"] == 9877
    assert "rerun rerun+http://127.0.0.1:9877/proxy" in (ROOT / "README.md").read_text()


def test_screenshot_cut_keeps_the_static_scene_and_drops_later_rows(tmp_path):
    src, dst = tmp_path / "full.rrd", tmp_path / "cut.rrd"
    rec = rr.RecordingStream("cruciswab-test", recording_id="cut")
    rec.set_sinks(rr.FileSink(str(src)))
    static_scene(rec, ROOT / "configs/station.toml", VIEW)
    lg = MonitorLogger(rec)
    t0 = 1_700_000_000_000_000_000
    for i in range(50):  # 5 s at 10 Hz
        lg.log_sample("motors/state", encode(motor_state(i, t0 + i * 100_000_000)), t0)
    rec.flush()
    rec.disconnect()
    assert cut(src, dst, 2.0) == ("cruciswab-test", "cut")
    r = rows(dst)
    assert r["plots/cable_mm"] == 21 + 1  # 0.0 .. 2.0 s, + its static series style
    assert r["world/station/holder"] == 1
