"""Vision benchmark: detection + pose fps at 640x480 with 1 and 6 markers, sim-camera render rate, accuracy."""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.messages import decode, encode  # noqa: E402
from services.robot_model import model as m  # noqa: E402
from services.robot_model.robot import load_model  # noqa: E402
from services.sim.stage import StageParams  # noqa: E402
from services.sim.truth import ModelError  # noqa: E402
from services.sim.world import World  # noqa: E402
from services.station import geometry as g  # noqa: E402
from services.station.station import load_station  # noqa: E402
from services.vision.config import DetectorConfig, Intrinsics, MarkerConfig, RenderParams  # noqa: E402
from services.vision.detector import FiducialDetector  # noqa: E402
from services.vision.render import MarkerRenderer, MarkerView  # noqa: E402

FACING = np.diag([1.0, -1.0, -1.0])


def rate(fn: Callable[[int], Any], seconds: float) -> tuple[float, float, int]:
    """(calls per CPU second, calls per wall second, calls) of fn(k), after one warm-up call.

    Runs for `seconds` of this process's CPU time (or 4x that of wall time on a loaded machine). With
    OpenCV held to one thread, calls per CPU second is the single-core rate, whatever else is running.
    """
    fn(0)
    n, c0, t0 = 0, time.process_time(), time.perf_counter()
    while time.process_time() - c0 < seconds and time.perf_counter() - t0 < 4 * seconds:
        fn(n)
        n += 1
    return n / max(time.process_time() - c0, 1e-9), n / (time.perf_counter() - t0), n


def row(case: str, r: tuple[float, float, int]) -> dict[str, Any]:
    return {"case": case, "fps": r[0], "fps_wall": r[1], "frames": r[2]}


def grid(n: int, z: float) -> list[MarkerView]:
    return [MarkerView(i, 20.0, g.transform(FACING, [(i % 3 - 1) * 45.0, (i // 3 - 0.5) * 45.0 * (n > 3), z]))
            for i in range(n)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "vision.json"))
    ap.add_argument("--seconds", type=float, default=2.0, help="CPU seconds per measurement")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)  # one camera thread per service; the numbers are per core
    intr = Intrinsics()
    renderer = MarkerRenderer(intr, "DICT_4X4_50", RenderParams())
    markers = {i: MarkerConfig(i, f"obj{i}", 20.0) for i in range(6)}
    det = FiducialDetector(intr, DetectorConfig(), markers)
    rows: list[dict[str, Any]] = []

    for n in (1, 6):
        frames = [renderer.render(grid(n, 160.0), 0.1 * k) for k in range(8)]
        found = len(det.detect(frames[0]))
        assert found == n, f"expected {n} detections, got {found}"
        rows.append(row(f"detect + pose, {n} marker(s)", rate(lambda k, fr=frames: det.detect(fr[k % len(fr)]),
                                                             args.seconds)))
    empty = [renderer.render([], 0.1 * k) for k in range(8)]
    rows.append(row("detect, no marker", rate(lambda k: det.detect(empty[k % len(empty)]), args.seconds)))

    for n in (1, 6):
        views = grid(n, 160.0)
        rows.append(row(f"render 640x480, {n} marker(s)", rate(lambda k, v=views: renderer.render(v, 0.03 * k),
                                                               args.seconds)))

    # The whole sim camera path as the service runs it: world snapshot -> wire -> decode -> render -> detect.
    model = load_model(ROOT / "configs/robot.toml")
    st = load_station(ROOT / "configs/station.toml")
    world = World(st, model, ModelError(), StageParams(), "swab_holder")
    world.set_cables(m.cable_lengths(model, np.radians([0.0, 45.0, 0.0, 45.0])))
    from services.interfaces.sim import WorldState

    wire = encode(world.snapshot(1, 0))
    station_det = FiducialDetector(intr, DetectorConfig(), {mk.id: MarkerConfig(mk.id, mk.object, mk.size_mm)
                                                            for mk in st.markers})

    def sim_camera(k: int) -> int:
        w = decode(wire, WorldState)
        to_cam = g.inv(g.unflat(w.robot.camera_pose_world))
        img = renderer.render([MarkerView(mk.id, mk.size_mm, to_cam @ g.unflat(mk.pose_world)) for mk in w.markers],
                              0.03 * k)
        return len(station_det.detect(img))

    assert sim_camera(0) == 1, "the holder marker must be in view at the holder station"
    rows.append(row("sim camera: decode world + render + detect", rate(sim_camera, args.seconds)))
    img = renderer.render(grid(6, 160.0), 0.0)
    rows.append(row("JPEG encode 640x480 q80",
                    rate(lambda k: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80]), args.seconds)))

    # Accuracy at ~100 mm (the test's criterion), for the record.
    rng = np.random.default_rng(11)
    errs = []
    for k in range(100):
        R = g.rot_axis(rng.normal(size=3), math.radians(rng.uniform(0, 35))) @ FACING
        T = g.transform(R, [rng.uniform(-20, 20), rng.uniform(-15, 15), rng.uniform(90, 110)])
        obs = det.detect(renderer.render([MarkerView(k % 6, 20.0, T)], 0.1 * k))
        errs.append(float(np.linalg.norm(obs[0].T_cam_marker[:3, 3] - T[:3, 3])) if obs else math.inf)
    acc = {"frames": len(errs), "detected": int(np.isfinite(errs).sum()),
           "position_error_mm_median": float(np.median(errs)), "position_error_mm_p95": float(np.percentile(errs, 95)),
           "position_error_mm_max": float(np.max(errs))}

    w = max(len(r["case"]) for r in rows)
    print(f"{'case':<{w}}  {'fps (1 core)':>12}  {'fps (wall)':>10}  {'frames':>7}")
    for r in rows:
        print(f"{r['case']:<{w}}  {r['fps']:>12.1f}  {r['fps_wall']:>10.1f}  {r['frames']:>7d}")
    print(f"\naccuracy at 90-110 mm, 20 mm marker, tilt <= 35 deg: {acc['detected']}/{acc['frames']} detected, "
          f"position error median {acc['position_error_mm_median']:.3f} mm, p95 {acc['position_error_mm_p95']:.3f} mm, "
          f"max {acc['position_error_mm_max']:.3f} mm")
    out = {"machine": {"python": platform.python_version(), "opencv": cv2.__version__, "platform": platform.platform(),
                       "cv2_threads": 1},
           "resolution": [intr.width_px, intr.height_px], "rows": rows, "accuracy_100mm": acc}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
