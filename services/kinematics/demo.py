"""`swab kinematics-demo`: the kinematics service on an embedded router, queried over Zenoh, with plots."""

from __future__ import annotations

import argparse
import logging
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from services.common import pki, tls
from services.common.bus import BusConfig, RequestError, open_session, request, wait_alive
from services.common.config import setup_logging
from services.common.keys import Keys
from services.common.launch import ROOT, ServiceProcess, open_router, security_args
from services.interfaces.kinematics import (
    FkReply,
    FkRequest,
    IkReply,
    IkRequest,
    PlanMode,
    PlanReply,
    PlanRequest,
)

log = logging.getLogger("demo")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _fmt(v: list[float], digits: int = 3) -> str:
    return "[" + ", ".join(f"{x:.{digits}f}" for x in v) + "]"


def run_queries(session: zenoh.Session, keys: Keys) -> None:
    now = time.time_ns()
    alpha = [math.radians(a) for a in (30.0, -20.0, 40.0, 15.0)]
    fk = request(session, keys.kinematics_fk, FkRequest(id="demo-fk", stamp_ns=now, seq=0, alpha_rad=alpha), FkReply)
    tool = np.reshape(fk.tool_pose, (4, 4))
    print("FK  angles (deg)      ", _fmt([math.degrees(a) for a in alpha], 1))
    print("    cable lengths (mm)", _fmt(fk.cable_mm))
    print("    tool point (mm)   ", _fmt(tool[:3, 3].tolist()))

    back = request(session, keys.kinematics_fk,
                   FkRequest(id="demo-cfk", stamp_ns=now, seq=1, cable_mm=fk.cable_mm), FkReply)
    print("FK  from cables (deg) ", _fmt([math.degrees(a) for a in back.alpha_rad], 6))

    target = (tool[:3, 3] + np.array([10.0, -5.0, -5.0])).tolist()
    ik = request(session, keys.kinematics_ik,
                 IkRequest(id="demo-ik", stamp_ns=now, seq=2, target_mm=target, alpha0_rad=alpha), IkReply)
    print("IK  target (mm)       ", _fmt(target))
    print("    angles (deg)      ", _fmt([math.degrees(a) for a in ik.alpha_rad], 3))
    print(f"    residual           {ik.position_residual_mm:.2e} mm")
    try:
        request(session, keys.kinematics_ik,
                IkRequest(id="demo-ik-far", stamp_ns=now, seq=3, target_mm=[0.0, 0.0, 500.0]), IkReply)
    except RequestError as exc:
        print(f"IK  [0, 0, 500] mm  -> {exc.code}: {exc.message[:160]}")

    plan = request(session, keys.kinematics_plan, PlanRequest(
        id="demo-plan", stamp_ns=now, seq=4, mode=PlanMode.CARTESIAN, start_alpha_rad=alpha,
        target_mm=target, max_speed_mm_s=20.0, max_accel_mm_s2=50.0, rate_hz=50.0), PlanReply, timeout_s=30)
    print(f"PLAN cartesian line: {len(plan.points)} setpoints at {plan.rate_hz:.0f} Hz, "
          f"{plan.duration_s:.2f} s, fastest cable {plan.max_cable_speed_mm_s:.2f} mm/s")
    print("    first cables (mm)", _fmt(plan.points[0].cable_mm))
    print("    last cables (mm) ", _fmt(plan.points[-1].cable_mm))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swab kinematics-demo", description=__doc__)
    ap.add_argument("--out", default="runs/kinematics-demo", help="where plots and logs go")
    ap.add_argument("--insecure", action="store_true", help="plain TCP, no certificates (development only)")
    args = ap.parse_args(argv)
    setup_logging("WARNING")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    insecure = tls.insecure_requested(args.insecure)
    if not insecure:
        pki.ensure(pki.DEFAULT_DIR)  # secure by default: the local PKI is made on first use
    endpoint = tls.endpoint_for(f"tls/127.0.0.1:{_free_port()}", insecure)
    keys = Keys("swab")
    router = open_router(endpoint, pki=pki.DEFAULT_DIR, insecure=insecure)
    svc: ServiceProcess | None = None
    session: zenoh.Session | None = None
    try:
        svc = ServiceProcess("kinematics", ROOT / "configs/kinematics.toml", endpoint, log_dir=out,
                             extra=security_args(pki.DEFAULT_DIR, insecure))
        session = open_session(BusConfig(connect=[endpoint], pki=str(pki.DEFAULT_DIR), insecure=insecure), "operator")
        missing = wait_alive(session, [keys.alive("kinematics")], 30.0)
        if missing:
            print(f"demo: kinematics service did not come up:\n{svc.output()}", file=sys.stderr)
            return 1
        print(f"kinematics service alive on {endpoint}\n")
        run_queries(session, keys)
    except RequestError as exc:
        print(f"demo: request failed: {exc}", file=sys.stderr)
        return 1
    finally:
        if session is not None:
            session.close()
        if svc is not None:
            svc.stop()
        router.close()
    print("\nworkspace analysis (writes PNG plots):")
    rc = subprocess.call([sys.executable, "-m", "services.robot_model.workspace", "--out", str(out)], cwd=ROOT)
    print(f"\nresults in {out}/")
    return rc


if __name__ == "__main__":
    sys.exit(main())
