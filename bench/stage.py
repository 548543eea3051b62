"""Base-stage benchmark: the procedure's stage moves, old constant-speed model vs Ruckig, stop-and-go vs path.

The old model is services/sim/stage.py of commit 0548b8f (instant start and stop at the commanded speed),
loaded from git in this run. The new one is the Ruckig stage (services/sim/stage.py, stage_motion.py) with
configs/sim.toml's limits. Durations are the stage controller's own (what a waited move takes on the stage,
without the platform's control cycle that sees it at rest); the part over the bus measures wall time through
the platform service (run with SWAB_INSECURE=1, as `make bench` does).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.bus import request, wait_alive, zenoh_config  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.launch import ServiceProcess, open_router  # noqa: E402
from services.common.messages import encode  # noqa: E402
from services.interfaces.platform import BaseCmd, BaseReply, BaseRequest, BaseSegment  # noqa: E402
from services.interfaces.safety import Heartbeat  # noqa: E402
from services.sim.config import load_config  # noqa: E402
from services.sim.stage import BaseStage  # noqa: E402
from services.sim.stage_motion import stop_time_s  # noqa: E402
from services.station.station import load_station  # noqa: E402

BASELINE = "0548b8f"
_MOTION = tomllib.loads((ROOT / "configs/procedure.toml").read_text())["motion"]
# The procedure's stage speeds (configs/procedure.toml [motion]): contact, fine, free.
SLOW, BASE, FREE = (float(_MOTION[k]) for k in ("slow_speed_mm_s", "base_speed_mm_s", "free_speed_mm_s"))
Z = np.array([0.0, 0.0, 1.0])  # the robot base axis the insertions run along

# (name, start station, segments [(delta_mm base axes, speed)]); sequences run as stop-and-go or as a path.
GOTOS = [("goto home -> swab_holder", "home", "swab_holder"), ("goto swab_holder -> patient", "swab_holder", "patient"),
         ("goto patient -> tube_rack", "patient", "tube_rack"), ("goto tube_rack -> home", "tube_rack", "home")]
MOVES: list[tuple[str, str, list[tuple[np.ndarray, float]]]] = [
    ("place over the handle (30 mm lateral)", "swab_holder", [(np.array([30.0, 0.0, 0.0]), BASE)]),
    ("descent onto the handle (25 free + 6 slow)", "swab_holder", [(25.0 * Z, FREE), (6.0 * Z, SLOW)]),
    ("lift out of the sleeve (40 base + 80 free)", "swab_holder", [(-40.0 * Z, BASE), (-80.0 * Z, FREE)]),
    ("into the mouth, short of the wall (110 mm)", "patient", [(110.0 * Z, BASE)]),
    ("one contact step (1 mm)", "patient", [(1.0 * Z, SLOW)]),
    ("one stroke (3 mm lateral)", "patient", [(np.array([3.0, 0.0, 0.0]), SLOW)]),
    ("retract from the mouth (115 mm)", "patient", [(-115.0 * Z, BASE)]),
    ("into the tube (15 free, 10 slow, 78 base, 5 slow)", "tube_rack",
     [(15.0 * Z, FREE), (10.0 * Z, SLOW), (78.0 * Z, BASE), (5.0 * Z, SLOW)]),
    ("break-off follow step (1.5 mm)", "tube_rack", [(np.array([1.0, 0.0, 1.1]), SLOW)]),
    ("clear the rack (40 mm)", "tube_rack", [(-40.0 * Z, FREE)]),
    ("place then descend (30 lateral + 25 free + 6 slow)", "swab_holder",
     [(np.array([30.0, 0.0, 0.0]), BASE), (25.0 * Z, FREE), (6.0 * Z, SLOW)]),
]


def load_old_stage() -> Any:
    """services/sim/stage.py as of the baseline commit, as a module of its own."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BASELINE}:services/sim/stage.py"], check=True,
                         capture_output=True, text=True).stdout
    tmp = Path(tempfile.mkdtemp()) / "old_stage.py"
    tmp.write_text(src)
    spec = importlib.util.spec_from_file_location("old_stage", tmp)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# Over the bus (sim + platform processes, from the home station): sequences as waited moves vs one path.
BUS_SEQUENCES = [
    ("descent onto the handle (25 free + 6 slow)", [(25.0, FREE), (6.0, SLOW)]),
    ("lift out of the sleeve (40 base + 80 free)", [(40.0, BASE), (80.0, FREE)]),
    ("into the tube (15 free, 10 slow, 78 base, 5 slow)", [(15.0, FREE), (10.0, SLOW), (78.0, BASE), (5.0, SLOW)]),
]


def bus_bench(repeats: int) -> list[dict[str, Any]]:
    """Wall time of each sequence through the platform service: stop-and-go moves vs one path."""
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sk.getsockname()[1]}"
    keys = Keys("swab")
    router = open_router(endpoint)
    s = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[endpoint]))
    token = s.liveliness().declare_token(keys.alive("bench"))
    stop = threading.Event()
    n = [0]

    def beat() -> None:
        k = 0
        while not stop.wait(0.02):
            s.put(keys.safety_heartbeat, encode(Heartbeat(stamp_ns=time.time_ns(), seq=k, client="bench")))
            k += 1

    def cmd(c: BaseCmd, **kw: Any) -> BaseReply:
        n[0] += 1
        req = BaseRequest(id=f"b{n[0]}", stamp_ns=time.time_ns(), seq=n[0], cmd=c, client="bench", **kw)
        return request(s, keys.base_cmd, req, BaseReply, timeout_s=60.0)

    hb = threading.Thread(target=beat, daemon=True)
    hb.start()
    procs: list[ServiceProcess] = []
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="bench-stage-") as d:
            # Timing, not safety: lenient deadmen and link, so that a loaded machine's stall does not end a run.
            lenient = {"sim": [("link_timeout_s = 0.1", "link_timeout_s = 0.5")],
                       "platform": [("deadman_s = 0.1 ", "deadman_s = 0.5 "),
                                    ("reply_timeout_s = 0.05", "reply_timeout_s = 0.3")]}
            for name in ("sim", "platform"):
                text = (ROOT / f"configs/{name}.toml").read_text()
                for old, new in lenient[name]:
                    assert old in text, f"configs/{name}.toml has no {old!r}: update the bench"
                    text = text.replace(old, new)
                cfg = Path(d) / f"{name}.toml"
                cfg.write_text(text)
                procs.append(ServiceProcess(name, cfg, endpoint, log_dir=d))
                missing = wait_alive(s, [keys.alive(name)], 30.0)
                assert not missing, procs[-1].output()
            cmd(BaseCmd.ENABLE)
            for name, segs in BUS_SEQUENCES:
                total = sum(dz for dz, _ in segs)
                go, path = [], []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    for dz, v in segs:
                        rep = cmd(BaseCmd.MOVE, delta_mm=[0.0, 0.0, dz], speed_mm_s=v, wait=True)
                        assert rep.result == "arrived", rep
                    go.append(time.perf_counter() - t0)
                    cmd(BaseCmd.MOVE, delta_mm=[0.0, 0.0, -total], speed_mm_s=100.0, wait=True)
                    t0 = time.perf_counter()
                    rep = cmd(BaseCmd.PATH, segments=[BaseSegment(delta_mm=[0.0, 0.0, dz], speed_mm_s=v)
                                                      for dz, v in segs], wait=True)
                    assert rep.result == "arrived", rep
                    path.append(time.perf_counter() - t0)
                    cmd(BaseCmd.MOVE, delta_mm=[0.0, 0.0, -total], speed_mm_s=100.0, wait=True)
                rows.append({"name": name, "segments": len(segs), "stop_and_go_wall_s": float(np.median(go)),
                             "path_wall_s": float(np.median(path)), "repeats": repeats})
    finally:
        stop.set()
        hb.join()
        for p in reversed(procs):
            p.stop()
        token.undeclare()
        s.close()
        router.close()
    return rows


def run_to_rest(stage: Any, dt: float = 0.01) -> None:
    while stage.moving:
        stage.step(dt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "stage.json"))
    ap.add_argument("--quick", action="store_true", help="fewer repeats (planning time, bus sequences)")
    ap.add_argument("--no-bus", action="store_true", help="skip the part over the bus (sim + platform processes)")
    args = ap.parse_args(argv)
    repeats = 3 if args.quick else 30
    old_mod = load_old_stage()
    cfg = load_config(str(ROOT / "configs/sim.toml")).sim.stage
    station = load_station(ROOT / "configs/station.toml")

    def old(start: str) -> Any:
        return old_mod.BaseStage(station, old_mod.StageParams(transfer_speed_mm_s=cfg.transfer_speed_mm_s,
                                                              yaw_rate_deg_s=cfg.yaw_rate_deg_s), start)

    rows: list[dict[str, Any]] = []
    for name, start, target in GOTOS:
        t_old = old(start).goto(target)
        st = BaseStage(station, cfg, start)
        t_new = st.goto(target)
        run_to_rest(st)
        rows.append({"name": name, "segments": 1, "old_s": t_old, "ruckig_s": t_new, "path_s": None,
                     "junction_mm_s": [], "plan_ms": None})
    for name, start, segs in MOVES:
        t_old = 0.0
        o = old(start)
        for d, v in segs:  # old: stop-and-go at constant speed, instant starts and stops
            t_old += o.move(d, v)
            run_to_rest(o)
        st = BaseStage(station, cfg, start)
        t_stop_go = 0.0
        for d, v in segs:
            t_stop_go += st.move(d, v)
            run_to_rest(st)
        path_s, junctions, plan_ms = None, [], []
        for _ in range(repeats):
            st = BaseStage(station, cfg, start)
            t0 = time.perf_counter()
            dur = st.path(segs)
            plan_ms.append((time.perf_counter() - t0) * 1e3)
        if len(segs) > 1:
            path_s = dur
            junctions = [round(v, 3) for v in (st.profile.junction_mm_s if st.profile else [])]
        rows.append({"name": name, "segments": len(segs), "old_s": t_old, "ruckig_s": t_stop_go, "path_s": path_s,
                     "junction_mm_s": junctions, "plan_ms": float(np.median(plan_ms))})
    lim = cfg.limits()
    stops = {f"{v:g}": stop_time_s(v, lim) for v in (SLOW, BASE, FREE, 100.0, cfg.transfer_speed_mm_s)}

    print(f"{'stage move':52s} {'segs':>4s} {'old s':>7s} {'ruckig s':>9s} {'path s':>7s} {'path vs stop-go':>16s}"
          f" {'plan ms':>8s}  junction mm/s")
    for r in rows:
        path = "" if r["path_s"] is None else f"{r['path_s']:7.3f}"
        save = "" if r["path_s"] is None else f"{r['path_s'] - r['ruckig_s']:+.3f} s"
        plan_txt = "" if r["plan_ms"] is None else f"{r['plan_ms']:8.2f}"
        print(f"{r['name']:52s} {r['segments']:4d} {r['old_s']:7.3f} {r['ruckig_s']:9.3f} {path:>7s} {save:>16s}"
              f" {plan_txt:>8s}  {r['junction_mm_s'] or ''}")
    tot_old = sum(r["old_s"] for r in rows)
    tot_new = sum(r["ruckig_s"] for r in rows)
    tot_best = sum(r["path_s"] if r["path_s"] is not None else r["ruckig_s"] for r in rows)
    print(f"{'total (one of each)':52s} {'':4s} {tot_old:7.3f} {tot_new:9.3f} {tot_best:7.3f} "
          f"{tot_best - tot_new:+.3f} s (paths where there are segments)")
    print("controlled stop from v (s): " + ", ".join(f"{k} mm/s: {v:.3f}" for k, v in stops.items()))
    bus = [] if args.no_bus else bus_bench(1 if args.quick else 3)
    if bus:
        print(f"\n{'over the bus (sim + platform, wall time)':52s} {'segs':>4s} {'stop-go s':>10s} {'path s':>7s}"
              f" {'saved':>8s}")
        for b in bus:
            print(f"{b['name']:52s} {b['segments']:4d} {b['stop_and_go_wall_s']:10.3f} {b['path_wall_s']:7.3f}"
                  f" {b['stop_and_go_wall_s'] - b['path_wall_s']:+8.3f}")
    out = {
        "bench": "stage", "baseline": f"{BASELINE}:services/sim/stage.py (constant speed, instant start/stop)",
        "limits": {"accel_mm_s2": cfg.accel_mm_s2, "jerk_mm_s3": cfg.jerk_mm_s3,
                   "transfer_speed_mm_s": cfg.transfer_speed_mm_s},
        "speeds_mm_s": {"slow": SLOW, "base": BASE, "free": FREE}, "rows": rows,
        "totals_s": {"old": tot_old, "ruckig_stop_and_go": tot_new, "ruckig_with_paths": tot_best},
        "stop_s": stops, "bus": bus, "quick": args.quick, "python": platform.python_version(),
        "machine": platform.machine(),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
