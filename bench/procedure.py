"""Procedure bench: the default procedure's wall time per step, quiet and under a CPU hog, this tree vs the baseline.

The whole simulated stack (every service of configs/stack.toml's `sim` backend, the monitor included, each its
own process over Zenoh on a free loopback port, SWAB_INSECURE=1) runs the default procedure
(configs/procedure.toml as it is: no test speed-ups) N times quiet and N times with one busy process per core
at normal priority (as tests/conftest.py cpu_hog), interleaved. Only the devices' deadman margins get the
integration tests' loaded-machine values (tests/stack_util.FAST: 0.5 s), so a stall of the shared VM does not
fault a run; no procedure speed, force or timeout is touched.

Per step, from task/events (the runner's own record of every transition, command and reply, stamped on its
message clock): the duration, the queries sent, and where the time went: `stage`/`arm` motion (a waited base
move's reply minus its duration, a trajectory's reply plus its plan's duration; `motion` is their union, so
arm and stage moving together count once), `reply` (a query in flight outside any motion: round trips, a
waited move's overhead) and `input` (the rest: waits on inputs such as detections, force readings, the
suction seal, the dwell, a `done` event after the planned end, and the runner's own compute).

The baseline is the same bench run on the old tree (a worktree at 0548b8f, /work/base-wt, read-only), each
tree in its own worker process with its own services (cwd and PYTHONPATH = that tree).

  SWAB_INSECURE=1 .venv/bin/python bench/procedure.py [--runs 2] [--quick] [--no-baseline] [--base /work/base-wt]

Prints the table and writes bench/results/procedure.json.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

from benchutil import free_port

ROOT = Path(__file__).resolve().parents[1]
BASE_COMMIT = "0548b8f"
DEFAULT_BASE = Path("/work/base-wt")
RESULTS = ROOT / "bench/results/procedure.json"
STEPS = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release", "home"]
# Loaded-machine margins of the devices' deadmen (tests/stack_util.FAST): only keys the tree's configs have.
MARGINS: dict[str, dict[str, Any]] = {
    "motors.toml": {"motors": {"deadman_s": 0.5}},
    "platform.toml": {"platform": {"deadman_s": 0.5}, "backend": {"reply_timeout_s": 0.25}},
    "sim.toml": {"sim": {"stage": {"link_timeout_s": 0.5}}},
}
HOG = ("import os\nos.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\np = os.getppid()\n"
       "while os.getppid() == p:\n    for _ in range(2_000_000):\n        pass\n")


# --- worker: one tree's stack, N runs ------------------------------------------------------------------
def _merge_existing(base: dict[str, Any], over: dict[str, Any]) -> None:
    for k, v in over.items():
        if k not in base:
            continue
        if isinstance(v, dict) and isinstance(base[k], dict):
            _merge_existing(base[k], v)
        else:
            base[k] = v


def _config(tree: Path, tmp: Path) -> Path:
    import tomli_w

    d = tmp / "configs"
    shutil.copytree(tree / "configs", d)
    paths = {
        "task.toml": {"task": {"ledger": str(tmp / "ledger.sqlite"), "procedure": str(d / "procedure.toml"),
                               "pseudonym_key": str(tmp / "secrets/pseudonym.key")}},
        "sim.toml": {"sim": {"station": str(d / "station.toml"), "robot": str(d / "robot.toml")}},
    }
    for f in sorted(set(paths) | set(MARGINS)):
        data = tomllib.loads((d / f).read_text())
        _merge_existing(data, MARGINS.get(f, {}))
        for table, kv in paths.get(f, {}).items():
            data[table].update(kv)
        (d / f).write_text(tomli_w.dumps(data))
    return d




class _Events:
    def __init__(self, session: Any, keys: Any) -> None:
        from services.common.messages import decode
        from services.interfaces.task import TaskEvent

        self.items: list[dict[str, Any]] = []
        self.cv = threading.Condition()

        def add(s: Any) -> None:
            ev = decode(s.payload.to_bytes(), TaskEvent)
            row = {"t_ns": ev.stamp_ns, "rx_ns": time.time_ns(), "kind": str(ev.kind), "run_id": ev.run_id,
                   "dest": ev.dest.value if ev.dest else None, "trigger": ev.trigger, "reason": ev.reason,
                   "key": ev.key, "request": _slim(ev.request), "reply": _slim(ev.reply)}
            with self.cv:
                self.items.append(row)
                self.cv.notify_all()

        self.sub = session.declare_subscriber(keys.task_events, add)

    def wait_end(self, n0: int, timeout_s: float) -> list[dict[str, Any]]:
        def ended() -> bool:
            return any(e["kind"] == "transition" and e["dest"] in ("done", "fault", "idle") for e in self.items[n0:])
        with self.cv:
            self.cv.wait_for(ended, timeout_s)
            return list(self.items[n0:])


def _slim(reply: str) -> str:
    """A request or reply as kept: trajectories and plans carry every setpoint; only the scalars are needed."""
    if len(reply) < 4000:
        return reply
    try:
        obj = json.loads(reply)
    except ValueError:
        return reply[:4000]
    return json.dumps({k: v for k, v in obj.items() if not isinstance(v, list)})


def worker(tree: Path, loads: list[str], out: Path) -> None:
    import uuid

    from services.common.bus import BusConfig, open_session, request
    from services.common.keys import Keys
    from services.interfaces.task import Start, TaskReply
    from services.stack.config import load_stack
    from services.stack.launcher import Stack

    tmp = Path(tempfile.mkdtemp(prefix="swab-bench-proc-"))
    cfg = _config(tree, tmp)
    ep = f"tcp/127.0.0.1:{free_port()}"
    extra = {"monitor": ["--save", str(tmp / "monitor.rrd"), "--no-serve", "--no-spawn"]}
    st = Stack(load_stack(cfg), cfg, "sim", tmp / "logs", ep, extra)
    try:
        st.start()
    except BaseException:
        st.stop()  # whatever came up before the failure
        raise
    session = open_session(BusConfig(connect=[ep]))
    keys = Keys("swab")
    evs = _Events(session, keys)
    runs: list[dict[str, Any]] = []

    def cmd(c: Any) -> Any:
        return request(session, keys.task_cmd, c, TaskReply)

    def hdr() -> dict[str, Any]:
        return {"id": f"b-{uuid.uuid4().hex[:8]}", "stamp_ns": time.time_ns(), "seq": 0}

    try:
        for i, load in enumerate(loads):
            hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(os.cpu_count() or 1)] \
                if load == "hog" else []
            try:
                n0 = len(evs.items)
                t0 = time.monotonic()
                rep = cmd(Start(**hdr(), sample_id=f"B{i}", patient_id="P1"))
                assert rep.accepted, rep.reason
                events = evs.wait_end(n0, 600.0)
                wall = time.monotonic() - t0
            finally:
                for h in hogs:
                    h.terminate()
                for h in hogs:
                    h.wait(10)
            runs.append({"load": load, "wall_s": wall, "events": events})
            print(f"  {tree.name}: run {i + 1}/{len(loads)} ({load}): {wall:.1f} s, "
                  f"{_end_state(events)}", file=sys.stderr, flush=True)
            if _end_state(events).startswith("fault"):
                print(f"  {tree.name}: the runner is in fault: the other runs are skipped", file=sys.stderr)
                break
    finally:
        evs.sub.undeclare()
        session.close()
        st.stop()
    out.write_text(json.dumps(runs))
    if all(_end_state(r["events"]).startswith("done") for r in runs):
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        print(f"  {tree.name}: a run did not end in done: logs kept in {tmp / 'logs'}", file=sys.stderr)


def _end_state(events: list[dict[str, Any]]) -> str:
    tr = [e for e in events if e["kind"] == "transition"]
    return f"{tr[-1]['dest']} ({tr[-1]['reason'][:120]})" if tr else "no transition"


# --- analysis ------------------------------------------------------------------------------------------
def _union(iv: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for a, b in sorted(x for x in iv if x[1] > x[0]):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def _measure(iv: list[tuple[float, float]], lo: float, hi: float) -> float:
    return sum(max(0.0, min(b, hi) - max(a, lo)) for a, b in _union(iv))


def _minus(iv: list[tuple[float, float]], cut: list[tuple[float, float]], lo: float, hi: float) -> float:
    """Measure of `iv` outside `cut`, within [lo, hi]."""
    return _measure(iv, lo, hi) - _measure_inter(_union(iv), _union(cut), lo, hi)


def _measure_inter(a: list[tuple[float, float]], b: list[tuple[float, float]], lo: float, hi: float) -> float:
    tot = 0.0
    for x0, x1 in a:
        for y0, y1 in b:
            tot += max(0.0, min(x1, y1, hi) - max(x0, y0, lo))
    return tot


def analyse(events: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-step duration, queries and where the time went (see the module docstring)."""
    t = [(e["t_ns"] * 1e-9, e) for e in events]
    t0 = next(ts for ts, e in t if e["kind"] == "transition" and e["dest"] == "preflight")
    bounds: list[tuple[str, float]] = [(e["dest"], ts - t0) for ts, e in t if e["kind"] == "transition"]
    sent: dict[str, tuple[float, dict[str, Any]]] = {}
    inflight: list[tuple[float, float]] = []
    stage: list[tuple[float, float]] = []
    arm: list[tuple[float, float]] = []
    queries: list[tuple[float, str]] = []
    plan_s: dict[str, float] = {}
    last_plan = 0.0
    for ts, e in t:
        if e["kind"] != "command":
            continue
        ts -= t0
        if e["request"]:
            try:
                req = json.loads(e["request"])
            except ValueError:
                continue
            rid = req.get("id")
            if rid:
                sent[rid] = (ts, req)
                queries.append((ts, e["trigger"]))
                if e["trigger"] == "Trajectory":
                    plan_s[rid] = last_plan
            continue
        try:
            rep = json.loads(e["reply"])
        except ValueError:
            continue
        rid = rep.get("id")
        if rid not in sent:
            continue
        ts0, req = sent.pop(rid)
        inflight.append((ts0, ts))
        if "rate_hz" in rep and "duration_s" in rep:
            last_plan = float(rep["duration_s"])
        if req.get("cmd") in ("goto", "move", "path"):
            d = float(rep.get("duration_s") or 0.0)
            stage.append((ts - d, ts) if req.get("wait") else (ts, ts + d))
        if rid in plan_s:
            arm.append((ts, ts + plan_s[rid]))
    motion = stage + arm
    steps: dict[str, dict[str, Any]] = {}
    for (name, a), (_, b) in itertools.pairwise(bounds):
        if name not in STEPS:
            continue
        dur = b - a
        mo = _measure(motion, a, b)
        rp = _minus(inflight, motion, a, b)
        qs = [q for ts, q in queries if a <= ts < b]
        steps[name] = {"s": dur, "queries": len(qs), "motion_s": mo, "stage_s": _measure(stage, a, b),
                       "arm_s": _measure(arm, a, b), "reply_s": rp, "input_s": max(0.0, dur - mo - rp),
                       "by_type": {k: qs.count(k) for k in sorted(set(qs))}}
    end = bounds[-1][1]
    return {"total_s": end, "end": bounds[-1][0], "steps": steps}


def _summ(runs: list[dict[str, Any]], load: str) -> dict[str, Any] | None:
    rs = [r["analysis"] for r in runs if r["load"] == load and r["analysis"]["end"] == "done"]
    if not rs:
        return None
    keys = ("s", "queries", "motion_s", "stage_s", "arm_s", "reply_s", "input_s")
    steps = {n: {k: sum(r["steps"][n][k] for r in rs) / len(rs) for k in keys} for n in STEPS
             if all(n in r["steps"] for r in rs)}
    return {"n": len(rs), "total_s": sum(r["total_s"] for r in rs) / len(rs),
            "totals": [r["total_s"] for r in rs], "steps": steps}


def run_tree(tree: Path, loads: list[str]) -> list[dict[str, Any]]:
    """The runs in stacks of four: the simulated station holds four swabs and four tubes (a refill of the
    runner's inventory does not restock the simulator), so each stack runs slots 0-3 and tubes t1-t4."""
    runs: list[dict[str, Any]] = []
    for k in range(0, len(loads), 4):
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            out = Path(f.name)
        env = {**os.environ, "SWAB_INSECURE": "1", "PYTHONPATH": str(tree)}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(tree), "--loads",
               ",".join(loads[k:k + 4]), "--out", str(out)]
        subprocess.run(cmd, cwd=tree, env=env, check=True)
        runs += json.loads(out.read_text())
        out.unlink()
    for r in runs:
        r["analysis"] = analyse(r["events"])
    return runs


def _table(label: str, s: dict[str, Any] | None, ref: dict[str, Any] | None = None) -> list[str]:
    if s is None:
        return [f"{label}: no completed run"]
    lines = [f"{label} (mean of {s['n']}; totals {', '.join(f'{x:.1f}' for x in s['totals'])} s)",
             f"  {'step':<14}{'s':>7}{'qry':>5}{'motion':>8}{'stage':>7}{'arm':>6}{'reply':>7}{'input':>7}"
             + (f"{'before':>8}" if ref else "")]
    for n, v in s["steps"].items():
        before = f"{ref['steps'][n]['s']:8.1f}" if ref and n in ref["steps"] else ""
        lines.append(f"  {n:<14}{v['s']:7.1f}{v['queries']:5.0f}{v['motion_s']:8.1f}{v['stage_s']:7.1f}"
                     f"{v['arm_s']:6.1f}{v['reply_s']:7.1f}{v['input_s']:7.1f}{before}")
    tot = f"{ref['total_s']:8.1f}" if ref else ""
    lines.append(f"  {'total':<14}{s['total_s']:7.1f}{'':5}{'':8}{'':7}{'':6}{'':7}{'':7}{tot}")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=2, help="runs per load condition (quiet, hog) and tree")
    ap.add_argument("--quick", action="store_true", help="one quiet run per tree")
    ap.add_argument("--no-baseline", action="store_true", help="this tree only")
    ap.add_argument("--base", type=Path, default=DEFAULT_BASE, help=f"a worktree at {BASE_COMMIT}")
    ap.add_argument("--tree", type=Path, default=ROOT, help="the tree measured as `new` (default: this one; a "
                    "copy of it keeps a run off files being edited meanwhile)")
    ap.add_argument("--events", type=Path, help="also write every run's task/events here (JSON)")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--loads", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker is not None:
        worker(a.worker, a.loads.split(","), a.out)
        return 0
    # quiet, hog, hog, quiet per stack: slots 0 and 3 (x -40/+40 mm) and tubes t1/t4 quiet, the inner ones
    # loaded, so each condition sees the same station geometry.
    loads = ["quiet"] if a.quick else (["quiet", "hog", "hog", "quiet"] * a.runs)[:2 * a.runs]
    trees = {"new": a.tree.resolve()}
    if not a.no_baseline:
        if not (a.base / "services").is_dir():
            subprocess.run(["git", "worktree", "add", str(a.base), BASE_COMMIT], cwd=ROOT, check=True)
        trees["base"] = a.base
    res: dict[str, Any] = {"cpus": os.cpu_count(), "loads": loads, "base_commit": BASE_COMMIT, "trees": {}}
    every: dict[str, Any] = {}
    for name, tree in trees.items():
        runs = run_tree(tree, loads)
        every[name] = [{"load": r["load"], "events": r["events"]} for r in runs]
        res["trees"][name] = {"path": str(tree), "runs": [{k: v for k, v in r.items() if k != "events"}
                                                           for r in runs],
                              "quiet": _summ(runs, "quiet"), "hog": _summ(runs, "hog")}
    out: list[str] = []
    for name in trees:
        for r in res["trees"][name]["runs"]:
            an = r["analysis"]
            out.append(f"{name} {r['load']:<5} {an['total_s']:5.1f} s -> {an['end']}: " + " ".join(
                f"{n} {v['s']:.1f}" for n, v in an["steps"].items()))
    base = res["trees"].get("base", {})
    for name in trees:
        for load in ("quiet", "hog"):
            s = res["trees"][name][load]
            if load in loads or s is not None:
                out += _table(f"{name} tree, {load}", s, base.get(load) if name == "new" else None)
    for name in trees:
        q, h = res["trees"][name]["quiet"], res["trees"][name]["hog"]
        if q and h:
            res["trees"][name]["ratio_hog_quiet"] = h["total_s"] / q["total_s"]
            out.append(f"{name}: total quiet {q['total_s']:.1f} s, hog {h['total_s']:.1f} s, "
                       f"loaded/quiet {h['total_s'] / q['total_s']:.3f}")
    print("\n".join(out))
    if a.events is not None:
        a.events.write_text(json.dumps(every))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
