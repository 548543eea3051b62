"""How long `swab status` takes, and where the time goes: against a real secure stack (`swab up`, mutual TLS and
the generated ACL, sim backends) on a free port, started here and stopped at the end.

Measures, each `--n` times:
  wall          the whole `swab status` command as the operator runs it (a fresh interpreter: imports, TLS session,
                one liveliness get on alive/*, the Status query, close)
  import        `python -c "import services.cli"` alone (the interpreter and the console's imports)
  old wall      the previous implementation (services/task/cli.py at OLD, argparse; `status` only asked the runner;
                against a secure stack it fails at once: its session had no identity)
In one process, `--n` times: session open (TLS handshake), the liveliness get, the Status query, close.
Prints a table and writes bench/results/cli_status.json. ~1 min.

  .venv/bin/python bench/cli_status.py [--n 10]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchutil import free_port

ROOT = Path(__file__).resolve().parents[1]
SWAB = str(Path(sys.executable).parent / "swab")
OLD = "802e4e9"  # the last commit with the argparse `swab status`
OLD_RUNNER = """
import importlib.util, subprocess, sys
src = subprocess.check_output(["git", "-C", sys.argv[1], "show", sys.argv[2] + ":services/task/cli.py"])
spec = importlib.util.spec_from_loader("services.task.oldcli", loader=None)
mod = importlib.util.module_from_spec(spec)
mod.__package__ = "services.task"
exec(compile(src, "oldcli.py", "exec"), mod.__dict__)
sys.exit(mod.main(["status", "--connect", sys.argv[3]]))
"""


def timed(cmd: list[str], env: dict[str, str]) -> tuple[float, int]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd="/tmp", capture_output=True, text=True, env=env, timeout=60)
    return time.perf_counter() - t0, p.returncode


def stats(xs: list[float]) -> dict[str, float]:
    return {"median_ms": statistics.median(xs) * 1e3, "min_ms": min(xs) * 1e3, "max_ms": max(xs) * 1e3}


def in_process(ep: str, n: int) -> dict[str, dict[str, float]]:
    sys.path.insert(0, str(ROOT))
    from services.common.bus import BusConfig, open_session, request
    from services.common.keys import Keys
    from services.console.options import build
    from services.interfaces.task import Status, TaskReply

    keys, out = Keys("swab"), {"open": [], "liveliness get": [], "status query": [], "close": []}
    bus = BusConfig(zenoh=str(ROOT / "configs/zenoh/client.json5"), connect=[ep])
    for _ in range(n):
        t0 = time.perf_counter()
        s = open_session(bus, "operator")
        t1 = time.perf_counter()
        alive = [r for r in s.liveliness().get(keys.alive_all, timeout=1.0) if r.ok is not None]
        t2 = time.perf_counter()
        assert alive
        request(s, keys.task_cmd, build(Status, {}), TaskReply, timeout_s=5.0)
        t3 = time.perf_counter()
        s.close()
        t4 = time.perf_counter()
        for k, v in zip(out, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            out[k].append(v)
    return {k: stats(v) for k, v in out.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10, help="repetitions of each measurement")
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if k != "SWAB_INSECURE"}  # secure, as production
    ep = f"tls/127.0.0.1:{free_port()}"
    logs = Path(tempfile.mkdtemp(prefix="bench-cli-"))
    up = subprocess.Popen([SWAB, "up", "--endpoint", ep, "--log-dir", str(logs)], cwd="/tmp", env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while timed([SWAB, "status", "--connect", ep], env)[1] != 0:
            if time.monotonic() > deadline or up.poll() is not None:
                raise SystemExit(f"the stack did not come up (logs in {logs})")
        res: dict[str, object] = {"n": args.n, "load_1min": os.getloadavg()[0]}
        cmds = {"wall": [SWAB, "status", "--connect", ep], "import": [sys.executable, "-c", "import services.cli"],
                "old wall": [sys.executable, "-c", OLD_RUNNER, str(ROOT), OLD, ep]}
        rows: dict[str, list[float]] = {k: [] for k in cmds}
        codes: dict[str, set[int]] = {k: set() for k in cmds}
        for _ in range(args.n):  # interleaved, so the machine's load falls on each alike
            for k, cmd in cmds.items():
                took, rc = timed(cmd, env)
                rows[k].append(took)
                codes[k].add(rc)
        # The old one never asked in a secure stack: its session had no identity (BusError, exit 1).
        res["exit_codes"] = {k: sorted(v) for k, v in codes.items()}
        res["subprocess"] = {k: stats(v) for k, v in rows.items()}
        res["in_process"] = in_process(ep, args.n)
    finally:
        up.terminate()
        up.wait(60)
    print(f"swab status against a secure stack, n={args.n}, load {res['load_1min']:.1f}; exit codes "
          f"{res['exit_codes']}")
    for group in ("subprocess", "in_process"):
        for k, v in res[group].items():  # type: ignore[attr-defined]
            print(f"  {k:<16} median {v['median_ms']:7.1f} ms  min {v['min_ms']:7.1f}  max {v['max_ms']:7.1f}")
    out = ROOT / "bench/results/cli_status.json"
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
