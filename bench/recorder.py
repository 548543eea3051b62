"""Recorder benchmark: zero-loss throughput of small messages, alone and beside 640x480 JPEG frames at 30 fps."""

from __future__ import annotations

import argparse
import json
import platform
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchutil import free_port  # noqa: E402

from services.common.bus import wait_alive, zenoh_config  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.launch import open_router  # noqa: E402
from services.common.messages import encode  # noqa: E402
from services.interfaces.safety import Heartbeat  # noqa: E402
from services.record.reader import read_recording  # noqa: E402

KEYS = Keys("swab")
CLIENT = ROOT / "configs/zenoh/client.json5"
BLOCK = zenoh.CongestionControl.BLOCK


def camera_frame(i: int) -> bytes:
    """A camera-like 640x480 scene (gradient, shapes, sensor noise) as JPEG, quality 85."""
    y, x = np.mgrid[0:480, 0:640]
    img = np.stack([(x * 255 // 640), (y * 255 // 480), ((x + y + 7 * i) % 256)], -1).astype(np.uint8)
    cv2.circle(img, (320 + 3 * i % 200, 240), 60, (40, 200, 90), -1)
    cv2.rectangle(img, (50, 50), (200, 160), (230, 230, 230), 3)
    noise = np.random.default_rng(i).normal(0, 6, img.shape)
    img = np.clip(img + noise, 0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()




def wait_written(session: zenoh.Session, n: int, timeout: float) -> dict[str, Any]:
    for rep in session.get(f"{KEYS.prefix}/record/status?received={n};timeout={timeout}", timeout=timeout + 2):
        if rep.ok is not None:
            return dict(json.loads(rep.ok.payload.to_bytes()))
    return {}


def run_level(session: zenoh.Session, rate: float | None, seconds: float, frames: bool, tag: str,
              base: int, frame_data: list[bytes]) -> dict[str, Any]:
    """Publish small messages at `rate` per second (None = as fast as possible) for `seconds`."""
    pub = session.declare_publisher(KEYS.safety_heartbeat, congestion_control=BLOCK)
    cam = session.declare_publisher(KEYS.tool_camera_frame, congestion_control=BLOCK)
    stop = threading.Event()
    n_frames = [0]

    def camera() -> None:
        t0 = time.perf_counter()
        while not stop.is_set():
            cam.put(frame_data[n_frames[0] % len(frame_data)])
            n_frames[0] += 1
            stop.wait(max(0.0, t0 + n_frames[0] / 30.0 - time.perf_counter()))

    th = threading.Thread(target=camera, daemon=True)
    if frames:
        th.start()
    t0 = time.perf_counter()
    sent = 0
    payloads = [encode(Heartbeat(stamp_ns=time.time_ns(), seq=i, client=tag)) for i in range(1000)]
    while (now := time.perf_counter()) - t0 < seconds:
        due = int((now - t0) * rate) + 1 if rate else sent + 200
        while sent < due:
            pub.put(payloads[sent % 1000])
            sent += 1
        if rate:
            time.sleep(0.0005)
    t_pub = time.perf_counter() - t0
    stop.set()
    if frames:
        th.join()
    total = base + sent + n_frames[0]
    st = wait_written(session, total, 30.0)
    t_done = time.perf_counter() - t0
    pub.undeclare()
    cam.undeclare()
    return {"tag": tag, "target_rate": rate, "frames_30fps": frames, "sent": sent, "frames_sent": n_frames[0],
            "publish_s": t_pub, "publish_rate": sent / t_pub, "written_total": st.get("written", 0),
            "expected_total": total, "all_written_s": t_done, "recorder_rate": sent / t_done,
            "lag_s": t_done - t_pub}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "recorder.json"))
    ap.add_argument("--seconds", type=float, default=2.5, help="duration of each level")
    ap.add_argument("--rates", default="5000,20000,40000,max", help="small messages/s per level (max: unpaced)")
    args = ap.parse_args(argv)
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(ep)
    session = zenoh.open(zenoh_config(CLIENT, connect=[ep]))
    out_dir = Path(args.out).parent
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "recorder-bench.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "services.record.cli", "record", "-o", str(path),
                             "--connect", ep], cwd=ROOT, stdout=subprocess.DEVNULL)
    frame_data = [camera_frame(i) for i in range(30)]
    levels: list[dict[str, Any]] = []
    try:
        if wait_alive(session, [KEYS.alive("recorder")], 20.0):
            raise SystemExit("recorder did not come up")
        written = 0
        for frames in (False, True):
            for r in args.rates.split(","):
                rate = None if r == "max" else float(r)
                tag = f"r{r}f{int(frames)}"
                lv = run_level(session, rate, args.seconds, frames, tag, written, frame_data)
                written = lv["expected_total"]
                levels.append(lv)
                print(f"  {tag}: sent {lv['sent']} at {lv['publish_rate']:.0f}/s, all written after "
                      f"{lv['all_written_s']:.2f} s", flush=True)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        session.close()
        router.close()
    res = read_recording(path)
    counts: dict[str, int] = {}
    frames_rec = 0
    for m in res.messages:
        if m.topic == KEYS.safety_heartbeat:
            tag = json.loads(m.data)["client"]
            counts[tag] = counts.get(tag, 0) + 1
        elif m.topic == KEYS.tool_camera_frame:
            frames_rec += 1
    for lv in levels:
        lv["recorded"] = counts.get(lv["tag"], 0)
        lv["lost"] = lv["sent"] - lv["recorded"]
    frames_sent = sum(lv["frames_sent"] for lv in levels)
    size = path.stat().st_size
    print()
    print(f"{'level':>12} {'frames':>6} {'sent':>7} {'pub/s':>8} {'recorded':>8} {'lost':>5} "
          f"{'rec msg/s':>9} {'lag s':>6}")
    for lv in levels:
        print(f"{lv['target_rate'] or 'max'!s:>12} {'30fps' if lv['frames_30fps'] else '-':>6} {lv['sent']:>7} "
              f"{lv['publish_rate']:>8.0f} {lv['recorded']:>8} {lv['lost']:>5} {lv['recorder_rate']:>9.0f} "
              f"{lv['lag_s']:>6.2f}")
    # Sustained: messages written per second with nothing lost (the unpaced level measures the writer's limit).
    # Kept up: the highest paced rate written with under 0.5 s of backlog at the end.
    best = {f: max((lv["recorder_rate"] for lv in levels if lv["lost"] == 0 and lv["frames_30fps"] == f),
                   default=0.0) for f in (False, True)}
    kept = {f: max((lv["target_rate"] or 0.0 for lv in levels if lv["lost"] == 0 and lv["lag_s"] < 0.5
                    and lv["target_rate"] and lv["frames_30fps"] == f), default=0.0) for f in (False, True)}
    print(f"\nzero-loss small messages/s: {best[False]:.0f} sustained ({kept[False]:.0f}/s kept up live) alone; "
          f"{best[True]:.0f} sustained ({kept[True]:.0f}/s kept up live) beside 30 fps 640x480 JPEG "
          f"({len(frame_data[0])} B/frame); frames {frames_rec}/{frames_sent} recorded; file {size / 1e6:.1f} MB; "
          f"reader: {'ok' if res.ok else res.errors}")
    result = {
        "bench": "recorder", "python": platform.python_version(), "machine": platform.machine(),
        "cpus": len(__import__("os").sched_getaffinity(0)), "chunk_size": 65536, "levels": levels,
        "zero_loss_msgs_per_s": best[False], "zero_loss_msgs_per_s_with_frames": best[True],
        "kept_up_msgs_per_s": kept[False], "kept_up_msgs_per_s_with_frames": kept[True],
        "frame_bytes": len(frame_data[0]), "frames_sent": frames_sent, "frames_recorded": frames_rec,
        "file_bytes": size, "reader_errors": res.errors,
    }
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    path.unlink()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
