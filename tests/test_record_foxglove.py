"""The recorder's derived Foxglove channels: the camera as foxglove.CompressedImage, the frames as FrameTransforms."""

from __future__ import annotations

import base64
import collections
import json
import queue
import time
import warnings
from pathlib import Path
from typing import Any

import cv2
import msgspec
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from services.common.keys import Keys
from services.common.messages import encode
from services.interfaces.kinematics import KinematicsState
from services.interfaces.platform import BaseState, BaseStatus
from services.interfaces.toolhead import Detection, Detections, FrameHeader
from services.record import foxglove_msgs as fx
from services.record.foxglove_camera import CameraModel
from services.record.foxglove_convert import main as add_foxglove_main
from services.record.foxglove_derive import FoxgloveDeriver, frame_transform
from services.record.reader import read_recording
from services.record.recorder import Recorder
from services.record.replay import Replayer
from services.robot_model import model as m
from services.robot_model.robot import load_model
from services.station.geometry import rot_rpy, transform
from services.station.station import load_station

from .conftest import ROOT

with warnings.catch_warnings():  # foxglove.schemas is the deprecated alias; foxglove.messages is current
    warnings.simplefilter("ignore", DeprecationWarning)
    import foxglove.messages as fm

MODEL = load_model(ROOT / "configs/robot.toml")
STATION = load_station(ROOT / "configs/station.toml")
BLOCK = zenoh.CongestionControl.BLOCK
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])  # configs/vision.toml


def rot_of(q: dict[str, float]) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def assert_transform(tf: dict[str, Any], T_mm: np.ndarray, stamp_ns: int) -> None:
    """translation (m) and rotation of a decoded FrameTransform equal the 4x4 pose (mm); unit quaternion."""
    q = tf["rotation"]
    assert abs(sum(v * v for v in q.values()) - 1.0) < 1e-9
    np.testing.assert_allclose(rot_of(q), T_mm[:3, :3], atol=1e-9)
    t = tf["translation"]
    np.testing.assert_allclose([t["x"], t["y"], t["z"]], T_mm[:3, 3] / 1000.0, atol=1e-12)
    assert tf["timestamp"] == {"sec": stamp_ns // 10**9, "nsec": stamp_ns % 10**9}


# --- pure functions ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("rpy_deg", [(0, 0, 0), (0, 0, 90), (180, 0, 0), (0, 180, 0), (0, 0, 180),
                                     (30, -60, 170), (179.9, 0.1, -90), (-90, 89.9, 45)])
def test_frame_transform_is_the_pose_in_metres_with_a_unit_quaternion(rpy_deg: tuple[float, ...]) -> None:
    T = transform(rot_rpy(np.radians(rpy_deg)), [120.0, -40.0, 1150.0])
    stamp = 1_700_000_000_123_456_789
    tf = json.loads(msgspec.json.encode(frame_transform("base", "tip", T.reshape(-1).tolist(), stamp)))
    assert tf["parent_frame_id"] == "base" and tf["child_frame_id"] == "tip"
    assert_transform(tf, T, stamp)
    assert tf["rotation"]["w"] >= 0


def test_frame_transform_of_the_docs_example() -> None:
    # Foxglove's own example: a 90 deg turn about z is (0, 0, 0.707, 0.707).
    tf = frame_transform("a", "b", transform(rot_rpy([0, 0, np.pi / 2]), [1000.0, 2000.0, 0.0]), 0)
    assert (tf.translation.x, tf.translation.y, tf.translation.z) == (1.0, 2.0, 0.0)
    assert tf.rotation.z == pytest.approx(2 ** -0.5) and tf.rotation.w == pytest.approx(2 ** -0.5)


def foxglove_reads(schema: dict[str, Any], path: str = "") -> None:
    """The rules of Foxglove's JSON Schema reader (foxglove/studio packages/mcap-support parseJsonSchema.ts):
    objects with properties; fields boolean/string/number/integer/object/array; `contentEncoding` only
    base64 and not in arrays; array items of one of those types (an untyped item is an error); no $ref."""
    assert schema.get("type") == "object" and isinstance(schema.get("properties"), dict), path
    for name, field in schema["properties"].items():
        where = f"{path}.{name}"
        t = field.get("type")
        assert t in ("boolean", "string", "number", "integer", "object", "array"), (where, field)
        if t == "string":
            assert field.get("contentEncoding") in (None, "base64"), where
        elif t == "object":
            foxglove_reads(field, where)
        elif t == "array":
            items = field["items"]
            assert items.get("type") in ("boolean", "string", "number", "integer", "object"), (where, items)
            if items["type"] == "string":
                assert "contentEncoding" not in items, where
            if items["type"] == "object":
                foxglove_reads(items, where)


@pytest.mark.parametrize("name", sorted(fx.TYPES))
def test_schemas_are_self_contained_and_named_for_foxglove(name: str) -> None:
    text = fx.schema_data(name).decode()
    doc = json.loads(text)
    assert doc["title"] == name and doc["type"] == "object" and "$ref" not in text and "$defs" not in text
    foxglove_reads(doc)
    if name == "foxglove.CompressedImage":  # how Foxglove knows to base64-decode the image of a JSON message
        assert doc["properties"]["data"] == {"type": "string", "contentEncoding": "base64"}


def test_marker_projection_is_opencvs_with_distortion() -> None:
    cam = CameraModel(640, 480, 610.0, 590.0, 320.5, 241.0, (-0.21, 0.08, 0.001, -0.002, 0.01), {})
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-80, 80, 50), rng.uniform(-60, 60, 50), rng.uniform(150, 600, 50)])
    Kd = np.array([[610.0, 0, 320.5], [0, 590.0, 241.0], [0, 0, 1]])
    want, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), Kd, np.array(cam.dist))
    np.testing.assert_allclose(cam.project(pts), want.reshape(-1, 2), atol=1e-9)


# --- the Foxglove SDK's own message classes accept every field we write ------------------------------------
_NESTED = {"timestamp": fm.Timestamp, "lifetime": fm.Duration, "translation": fm.Vector3, "rotation": fm.Quaternion,
           "position": fm.Vector3, "orientation": fm.Quaternion, "size": fm.Vector3, "color": fm.Color,
           "pose": fm.Pose, "points": fm.Point3, "cubes": fm.CubePrimitive, "lines": fm.LinePrimitive,
           "entities": fm.SceneEntity, "transforms": fm.FrameTransform, "outline_color": fm.Color,
           "fill_color": fm.Color, "text_color": fm.Color, "background_color": fm.Color, "texts": fm.TextAnnotation}
# The same field name, another type, by parent.
_BY_PARENT = {(fm.ImageAnnotations, "points"): fm.PointsAnnotation, (fm.PointsAnnotation, "points"): fm.Point2,
              (fm.TextAnnotation, "position"): fm.Point2}
_ENUMS = {(fm.LinePrimitive, "type"): fm.LinePrimitiveLineType, (fm.PointsAnnotation, "type"): fm.PointsAnnotationType}


def to_sdk(cls: Any, d: dict[str, Any]) -> Any:
    """Build foxglove-sdk's message from our JSON: an unknown field name or a wrong type raises."""
    kw: dict[str, Any] = {}
    for k, v in d.items():
        sub = _BY_PARENT.get((cls, k)) or _NESTED.get(k)
        if k == "data":
            v = base64.b64decode(v)
        elif (cls, k) in _ENUMS:
            enum = _ENUMS[cls, k]
            v = next(getattr(enum, n) for n in dir(enum) if not n.startswith("_") and n not in ("name", "value")
                     and getattr(enum, n).value == v)
        elif isinstance(v, dict):
            v = to_sdk(sub, v)
        elif isinstance(v, list):
            if not v:
                continue
            if isinstance(v[0], dict):
                v = [to_sdk(sub, e) for e in v]
        kw[k] = v
    return cls(**kw)


# --- the recorder over a real router ---------------------------------------------------------------------
def kin_state(i: int, stamp_ns: int) -> KinematicsState:
    alpha = np.array([0.3, -0.4, 0.5, 0.2]) * np.sin(0.3 * (i + 1))
    pts, idx = m.backbone(MODEL, alpha, 8)
    return KinematicsState(
        stamp_ns=stamp_ns, seq=i, source_seq=i, alpha_rad=alpha.tolist(),
        cable_mm=m.cable_lengths(MODEL, alpha).tolist(), tip_pose=m.fk(MODEL, alpha).reshape(-1).tolist(),
        tool_pose=m.tool_pose(MODEL, alpha, False).reshape(-1).tolist(), backbone_mm=pts.tolist(),
        section_end_index=[int(j) for j in idx[1:]], cable_residual_mm=0.0)


def base_state(i: int, stamp_ns: int) -> BaseState:
    return BaseState(stamp_ns=stamp_ns, seq=i, status=BaseStatus.IDLE, station="patient",
                     offset_mm=[10.0 * i, -5.0, 2.5], velocity_mm_s=[0.0, 0.0, 0.0], moving=False)


def detections(i: int, frame_stamp_ns: int) -> Detections:
    # The bite block's marker (id 1, 20 mm) 300 mm ahead, a little off-axis and turned toward the camera.
    T = transform(rot_rpy(np.radians([180.0 + 5 * i, 10.0, 3.0])), [15.0 * i, -10.0, 300.0])
    d = Detection(object_id="patient", marker_id=1, pose_base=np.eye(4).reshape(-1).tolist(),
                  pose_camera=T.reshape(-1).tolist(), reprojection_error_px=0.3,
                  range_mm=float(np.linalg.norm(T[:3, 3])))
    return Detections(stamp_ns=frame_stamp_ns, seq=i, frame_stamp_ns=frame_stamp_ns, frame_seq=10 * i,
                      tip_stamp_ns=frame_stamp_ns, camera="tip", detections=[d])


def jpeg(i: int) -> bytes:
    img = np.zeros((120, 160, 3), np.uint8)
    cv2.circle(img, (40 + 20 * i, 60), 15, (0, 200, 255), -1)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def record_session(session: zenoh.Session, keys: Keys, path: Path, n: int = 3, **kw: Any) -> dict[str, list]:
    """Publish n kinematics states, base states and camera frames (with FrameHeader) into a Recorder."""
    sent: dict[str, list] = {"kin": [], "base": [], "frames": [], "dets": []}
    rec = Recorder(session, path, prefix=keys.prefix, queries=False, liveliness=False, token=False, **kw)
    rec.start()
    try:
        kp = session.declare_publisher(keys.kinematics_state, congestion_control=BLOCK)
        bp = session.declare_publisher(keys.base_state, congestion_control=BLOCK)
        cp = session.declare_publisher(keys.tool_camera_frame, congestion_control=BLOCK)
        dp = session.declare_publisher(keys.tool_detections, congestion_control=BLOCK)
        t0 = time.time_ns()
        for i in range(n):
            k, b = kin_state(i, t0 + i * 10_000_000), base_state(i, t0 + i * 10_000_000 + 1)
            h = FrameHeader(stamp_ns=t0 + i * 10_000_000 - 3_000_000, seq=i, frame_seq=10 * i, width_px=160,
                            height_px=120, camera="tip")
            kp.put(encode(k))
            bp.put(encode(b))
            cp.put(jpeg(i), attachment=encode(h))
            dets = detections(i, h.stamp_ns)
            dp.put(encode(dets))
            sent["dets"].append(dets)
            sent["kin"].append(k)
            sent["base"].append(b)
            sent["frames"].append((jpeg(i), h))
        # The recorder subscribes on this very session: samples arrive in order; its status queryable
        # answers once all are written (the writer thread answers, so "written" means in the file).
        replies = list(session.get(f"{keys.record_status}?received={4 * n};timeout=10", timeout=12))
        assert replies and replies[0].ok is not None
        assert json.loads(replies[0].ok.payload.to_bytes())["written"] == 4 * n
        for p in (kp, bp, cp, dp):
            p.undeclare()
    finally:
        st = rec.stop()
    assert st.written == 4 * n and st.dropped == 0
    return sent


def mcap_messages(path: Path) -> tuple[dict[str, Any], list[tuple[Any, Any, Any]]]:
    """Read with the mcap package's own reader (as Foxglove does): summary, and (schema, channel, message)."""
    with path.open("rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = list(r.iter_messages())
    assert summary is not None
    return {"channels": summary.channels, "schemas": summary.schemas}, msgs


def test_recording_has_foxglove_camera_and_frames(session: zenoh.Session, keys: Keys, tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    sent = record_session(session, keys, path)
    summary, msgs = mcap_messages(path)
    chans = {c.topic: c for c in summary["channels"].values()}
    for topic, schema in (("/camera", "foxglove.CompressedImage"), ("/tf", "foxglove.FrameTransforms"),
                          ("/scene/station", "foxglove.SceneUpdate"), ("/scene/robot", "foxglove.SceneUpdate")):
        c = chans[topic]
        sc = summary["schemas"][c.schema_id]
        assert (sc.name, sc.encoding, c.message_encoding) == (schema, "jsonschema", "json"), topic
        assert c.metadata["kind"] == "derived"
    # The raw channels are unchanged: the JPEG bytes as published, the states as JSON.
    assert chans[keys.tool_camera_frame].message_encoding == "jpeg"
    assert chans[keys.kinematics_state].message_encoding == "json"
    by: dict[str, list[Any]] = {}
    for _, ch, msg in msgs:
        by.setdefault(ch.topic, []).append(msg)
    assert [mm.data for mm in by[keys.tool_camera_frame]] == [f for f, _ in sent["frames"]]

    # The camera: same JPEG bytes, stamped when the image was taken (the FrameHeader), in the camera frame.
    imgs = [json.loads(mm.data) for mm in by["/camera"]]
    assert [base64.b64decode(d["data"]) for d in imgs] == [f for f, _ in sent["frames"]]
    for d, mm, (_, h) in zip(imgs, by["/camera"], sent["frames"], strict=True):
        assert d["format"] == "jpeg" and d["frame_id"] == "camera"
        assert d["timestamp"] == {"sec": h.stamp_ns // 10**9, "nsec": h.stamp_ns % 10**9}
        assert mm.publish_time == h.stamp_ns
        to_sdk(fm.CompressedImage, d)

    # The frames: base -> tip / tool per kinematics state, tip -> camera from the robot's mount,
    # world -> base from the station's nominal pose and the stage offset along the base axes.
    tfs = [json.loads(mm.data)["transforms"] for mm in by["/tf"]]
    kin_tfs = [t for t in tfs if t[0]["parent_frame_id"] == "base"]
    base_tfs = [t for t in tfs if t[0]["parent_frame_id"] == "world"]
    assert len(kin_tfs) == len(base_tfs) == 3
    for t, k in zip(kin_tfs, sent["kin"], strict=True):
        by_child = {x["child_frame_id"]: x for x in t}
        assert set(by_child) == {"tip", "tool", "camera"}
        assert_transform(by_child["tip"], np.reshape(k.tip_pose, (4, 4)), k.stamp_ns)
        assert_transform(by_child["tool"], np.reshape(k.tool_pose, (4, 4)), k.stamp_ns)
        assert by_child["camera"]["parent_frame_id"] == "tip"
        assert_transform(by_child["camera"], MODEL.camera, k.stamp_ns)
        to_sdk(fm.FrameTransforms, {"transforms": t})
    for t, b in zip(base_tfs, sent["base"], strict=True):
        want = STATION.station_base("patient").copy()
        want[:3, 3] += want[:3, :3] @ np.asarray(b.offset_mm)
        assert t[0]["child_frame_id"] == "base"
        assert_transform(t[0], want, b.stamp_ns)

    # The scene: the station's objects once, in the world frame; the backbone per section in the base frame.
    (station,) = [json.loads(mm.data) for mm in by["/scene/station"]]
    assert {e["id"] for e in station["entities"]} == {"swab_holder", "tube_rack", "patient"}
    assert all(e["frame_id"] == "world" and len(e["cubes"]) == 1 for e in station["entities"])
    robot = json.loads(by["/scene/robot"][0].data)
    (ent,) = robot["entities"]
    assert ent["frame_id"] == "base" and len(ent["lines"]) == 4
    for d in (station, robot):
        to_sdk(fm.SceneUpdate, d)

    # The camera's calibration once (configs/vision.toml), and each detection's marker outline on its frame,
    # where OpenCV projects the marker's corners.
    (cal,) = [json.loads(mm.data) for mm in by["/camera/calibration"]]
    assert (cal["frame_id"], cal["width"], cal["height"], cal["distortion_model"]) == ("camera", 640, 480, "plumb_bob")
    assert cal["K"] == [600.0, 0.0, 319.5, 0.0, 600.0, 239.5, 0.0, 0.0, 1.0]
    to_sdk(fm.CameraCalibration, cal)
    anns = [json.loads(mm.data) for mm in by["/camera/annotations"]]
    assert len(anns) == len(sent["dets"])
    for a, dets in zip(anns, sent["dets"], strict=True):
        (outline,) = a["points"]
        assert outline["type"] == 2 and outline["timestamp"] == msgspec.to_builtins(fx.Time.of_ns(dets.frame_stamp_ns))
        T = np.reshape(dets.detections[0].pose_camera, (4, 4))
        corners = np.array([[-10.0, 10, 0], [10, 10, 0], [10, -10, 0], [-10, -10, 0]])
        want, _ = cv2.projectPoints(corners, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, np.zeros(5))
        np.testing.assert_allclose([[p["x"], p["y"]] for p in outline["points"]], want.reshape(-1, 2), atol=1e-6)
        assert a["texts"][0]["text"].startswith("patient #1 ")
        to_sdk(fm.ImageAnnotations, a)

    # The project's reader validates the derived messages against their types too.
    res = read_recording(path)
    assert res.ok and res.invalid == 0, res.errors


def test_replay_publishes_only_the_raw_keys(session: zenoh.Session, keys: Keys, tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    record_session(session, keys, path, n=2)
    res = read_recording(path)
    assert {mm.kind for mm in res.messages} == {"sample", "derived"}
    got: queue.SimpleQueue[str] = queue.SimpleQueue()
    sub = session.declare_subscriber("**", lambda s: got.put(str(s.key_expr)))
    try:
        with Replayer(res, session, fast=True) as rp:
            assert rp.wait_matching(5.0) == []
            st = rp.run()
    finally:
        sub.undeclare()
    raw = {keys.kinematics_state, keys.base_state, keys.tool_camera_frame, keys.tool_detections}
    assert set(st.per_topic) == raw and st.published == 8
    seen = [got.get(timeout=5) for _ in range(8)]
    assert set(seen) == raw and got.empty()


def test_without_configs_the_tree_starts_at_base_and_foxglove_can_be_off(
    session: zenoh.Session, keys: Keys, tmp_path: Path,
) -> None:
    bare = tmp_path / "bare.mcap"
    record_session(session, keys, bare, n=1, foxglove=FoxgloveDeriver(keys.prefix, None, None, scene=False))
    _, msgs = mcap_messages(bare)
    topics = {ch.topic for _, ch, _ in msgs}
    assert {"/camera", "/tf"} <= topics and not any(t.startswith(("/scene", "/camera/")) for t in topics)
    (tf,) = [json.loads(mm.data)["transforms"] for _, ch, mm in msgs if ch.topic == "/tf"]
    assert {t["child_frame_id"] for t in tf} == {"tip", "tool"}  # no world (no station), no camera mount
    off = tmp_path / "off.mcap"
    record_session(session, keys, off, n=1, foxglove=False)
    _, msgs = mcap_messages(off)
    assert not any(ch.topic.startswith("/") for _, ch, _ in msgs)


def test_an_old_recording_gets_the_foxglove_channels(tmp_path: Path) -> None:
    src, dst = ROOT / "tests/data/nominal.mcap", tmp_path / "nominal-foxglove.mcap"
    assert add_foxglove_main([str(src), str(dst)]) == 0
    old, new = read_recording(src), read_recording(dst)
    assert new.ok and new.invalid == 0, new.errors

    def raw(res: Any) -> list[tuple]:
        return [(mm.kind, mm.topic, mm.data, mm.log_time, mm.publish_time, mm.zenoh_encoding)
                for mm in res.messages if mm.kind != "derived"]

    assert raw(new) == raw(old)  # every raw message as recorded, in the same order
    assert [mm.topic for mm in Replayer(new, None).messages] == [mm.topic for mm in Replayer(old, None).messages]
    n = collections.Counter(mm.topic for mm in new.messages)
    assert n["/tf"] == n["swab/base/state"] and n["/camera/annotations"] == n["swab/tool/detections"] > 0
    assert n["/scene/station"] == 1
    assert add_foxglove_main([str(dst), str(dst)]) == 2  # never over its own input
