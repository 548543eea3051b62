"""Foxglove's well-known message schemas (JSON encoding) as msgspec types, and their JSON Schemas.

Foxglove recognises a channel by its schema name (`foxglove.FrameTransforms`, ...) and, for JSON, reads
the JSON Schema only to find the base64 fields (`contentEncoding`), so the schemas are generated from
these types with every `$ref` inlined. Field names follow https://docs.foxglove.dev/docs/sdk/schemas;
tests/test_record_foxglove.py checks them against foxglove-sdk's own message classes.
Units are Foxglove's: metres, unit quaternions, {sec, nsec} timestamps.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Sequence
from functools import cache
from typing import Annotated, Any

import msgspec
import numpy as np

U32 = Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)]
Nsec = Annotated[int, msgspec.Meta(ge=0, le=999_999_999)]
Metres = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]
QuatPart = Annotated[float, msgspec.Meta(ge=-1.000001, le=1.000001)]
FrameId = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]
Unit = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]


class _Fox(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class Time(_Fox):
    sec: U32
    nsec: Nsec

    @classmethod
    def of_ns(cls, ns: int) -> Time:
        return cls(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class Vector3(_Fox):
    x: Metres
    y: Metres
    z: Metres


class Quaternion(_Fox):
    x: QuatPart
    y: QuatPart
    z: QuatPart
    w: QuatPart


class FrameTransform(_Fox):
    timestamp: Time
    parent_frame_id: FrameId
    child_frame_id: FrameId
    translation: Vector3  # of the child's origin in the parent frame, m
    rotation: Quaternion  # of the child frame in the parent frame


class FrameTransforms(_Fox):
    transforms: Annotated[list[FrameTransform], msgspec.Meta(max_length=64)]


class CompressedImage(_Fox):
    timestamp: Time
    frame_id: FrameId  # origin at the optical centre, x right, y down, z along the optical axis (OpenCV)
    data: bytes  # base64 in JSON
    format: Annotated[str, msgspec.Meta(pattern="^(jpeg|png|webp|avif)$")]


# --- SceneUpdate (the subset written: entities of lines and cubes) ----------------------------------------
class Color(_Fox):
    r: Unit
    g: Unit
    b: Unit
    a: Unit


class Pose(_Fox):
    position: Vector3
    orientation: Quaternion


class Point3(_Fox):
    x: Metres
    y: Metres
    z: Metres


class Duration(_Fox):
    sec: Annotated[int, msgspec.Meta(ge=-(2**31), le=2**31 - 1)]
    nsec: Nsec


class LinePrimitive(_Fox):
    type: Annotated[int, msgspec.Meta(ge=0, le=2)]  # 0 strip, 1 loop, 2 list
    pose: Pose
    thickness: Annotated[float, msgspec.Meta(ge=0.0, le=1_000.0)]
    scale_invariant: bool  # thickness in pixels when true, in metres when false
    points: Annotated[list[Point3], msgspec.Meta(max_length=10_000)]
    color: Color
    colors: Annotated[list[Color], msgspec.Meta(max_length=10_000)] = []  # per point; empty: `color`
    indices: Annotated[list[U32], msgspec.Meta(max_length=10_000)] = []  # empty: the points in order


class CubePrimitive(_Fox):
    pose: Pose  # of the cube's centre
    size: Vector3  # m
    color: Color


# The primitive lists never written (arrows, spheres, texts, ...) are left out rather than typed `Any`:
# Foxglove's JSON Schema reader rejects an array whose items have no type, and fills absent lists itself.
class SceneEntity(_Fox):
    timestamp: Time
    frame_id: FrameId
    id: Annotated[str, msgspec.Meta(min_length=1, max_length=128)]
    lifetime: Duration  # 0: until replaced or deleted
    frame_locked: bool  # true: moves with its frame when the frame's transform changes
    cubes: Annotated[list[CubePrimitive], msgspec.Meta(max_length=256)] = []
    lines: Annotated[list[LinePrimitive], msgspec.Meta(max_length=64)] = []


class SceneUpdate(_Fox):
    entities: Annotated[list[SceneEntity], msgspec.Meta(max_length=256)] = []


# --- the camera's calibration and the detections drawn on its images ----------------------------------------
Px = Annotated[float, msgspec.Meta(ge=-100_000.0, le=100_000.0)]


class CameraCalibration(_Fox):
    timestamp: Time
    frame_id: FrameId
    width: U32
    height: U32
    distortion_model: Annotated[str, msgspec.Meta(pattern="^(plumb_bob|rational_polynomial|kannala_brandt)?$")]
    D: Annotated[list[float], msgspec.Meta(max_length=16)]
    K: Annotated[list[float], msgspec.Meta(min_length=9, max_length=9)]  # row-major 3x3, pixels
    R: Annotated[list[float], msgspec.Meta(min_length=9, max_length=9)]
    P: Annotated[list[float], msgspec.Meta(min_length=12, max_length=12)]


class Point2(_Fox):
    x: Px
    y: Px


class PointsAnnotation(_Fox):
    timestamp: Time
    type: Annotated[int, msgspec.Meta(ge=0, le=4)]  # 1 points, 2 line loop, 3 line strip, 4 line list
    points: Annotated[list[Point2], msgspec.Meta(max_length=10_000)]
    outline_color: Color
    fill_color: Color
    thickness: Annotated[float, msgspec.Meta(ge=0.0, le=100.0)]  # px
    outline_colors: Annotated[list[Color], msgspec.Meta(max_length=10_000)] = []


class TextAnnotation(_Fox):
    timestamp: Time
    position: Point2  # bottom-left of the text, px
    text: Annotated[str, msgspec.Meta(max_length=256)]
    font_size: Annotated[float, msgspec.Meta(gt=0.0, le=200.0)]  # px
    text_color: Color
    background_color: Color


class ImageAnnotations(_Fox):
    points: Annotated[list[PointsAnnotation], msgspec.Meta(max_length=256)] = []
    texts: Annotated[list[TextAnnotation], msgspec.Meta(max_length=256)] = []


TYPES: dict[str, type[_Fox]] = {f"foxglove.{t.__name__}": t for t in (
    FrameTransform, FrameTransforms, CompressedImage, SceneUpdate, CameraCalibration, ImageAnnotations)}


def _inline(node: Any, defs: dict[str, Any]) -> Any:
    """Replace every `$ref` by its definition: Foxglove's JSON Schema walk does not follow references."""
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            return _inline(copy.deepcopy(defs[ref[len("#/$defs/"):]]), defs)
        return {k: _inline(v, defs) for k, v in node.items()}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


@cache
def schema_data(name: str) -> bytes:
    """The JSON Schema text of one of `TYPES`, self-contained, titled with its Foxglove name."""
    raw = msgspec.json.schema(TYPES[name])
    doc = _inline(raw, raw.get("$defs", {}))
    doc.pop("$defs", None)
    for defn in _walk(doc):
        title = defn.get("title")
        if isinstance(title, str) and not title.startswith("foxglove.") and defn.get("type") == "object":
            defn["title"] = title.lower() if title in ("Time", "Duration") else f"foxglove.{title}"
    doc["title"] = name
    return json.dumps(doc, sort_keys=True).encode()


def _walk(node: Any) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    if isinstance(node, dict):
        out.append(node)
        for v in node.values():
            out.extend(_walk(v))
    elif isinstance(node, list):
        for v in node:
            out.extend(_walk(v))
    return out


def quaternion(R: Sequence[Sequence[float]] | np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method, then normalised)."""
    m = np.asarray(R, dtype=np.float64)[:3, :3]
    t = m[0, 0] + m[1, 1] + m[2, 2]
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(max(1e-12, 1.0 + m[0, 0] - m[1, 1] - m[2, 2]))
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(max(1e-12, 1.0 + m[1, 1] - m[0, 0] - m[2, 2]))
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(max(1e-12, 1.0 + m[2, 2] - m[0, 0] - m[1, 1]))
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    n = math.sqrt(sum(v * v for v in q))
    x, y, z, w = (float(v / n) for v in q)
    return (x, y, z, w) if w >= 0 else (-x, -y, -z, -w)  # one sign for one rotation: easier to compare


__all__ = ["TYPES", "CameraCalibration", "Color", "CompressedImage", "CubePrimitive", "Duration", "FrameTransform",
           "FrameTransforms", "ImageAnnotations", "LinePrimitive", "Point2", "Point3", "PointsAnnotation", "Pose",
           "Quaternion", "SceneEntity", "SceneUpdate", "TextAnnotation", "Time", "Vector3", "quaternion",
           "schema_data"]
