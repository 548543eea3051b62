"""Stack bench: CPU (% of one core) and memory (RSS, USS, PSS) per service, idle and during one procedure run.

The stack is started as `swab up` starts it (`services.stack.launcher.Stack`: the embedded router in this
bench's child process, every service of configs/stack.toml as its own process, production configs), in plain
TCP (SWAB_INSECURE=1) on its own free port. The baseline is the tree at commit 0548b8f, measured in the same
run from the read-only worktree /work/base-wt (`git worktree add /work/base-wt 0548b8f`), with this venv.

Per tree: the stack comes up, settles, then an idle window (nothing commanded), then one full procedure run
(`start` on task/cmd, as the tests send it) measured from the accepted start to the end of the run. CPU is
the process's (and its children's) user+system time over the window divided by the wall time; RSS is the
mean of samples taken every 0.5 s (max alongside); USS and PSS are read once at the end of each window.
"router" is the launcher's own process: the embedded router, the stack's operator session and supervision
(`swab up`'s process), without this sampler's own CPU (its thread's time, subtracted and reported apart).

Only the safety margins are loosened (the moving actuators' deadmen and the simulated stage link 0.5 s, as
tests/stack_util.FAST does), so a stall of this shared machine does not end the measured run in a fault;
speeds, rates and the procedure are the production configs'.

    SWAB_INSECURE=1 .venv/bin/python bench/stack.py [--quick] [--idle-s S] [--only new|base] [--no-run]
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from benchutil import config_copy, free_port

HERE = Path(__file__).resolve().parent
MAIN = HERE.parent
BASE_COMMIT = "0548b8f"
BASE_WT = Path("/work/base-wt")
RESULTS = HERE / "results" / "stack.json"
MARGINS: dict[str, dict[str, Any]] = {
    "motors.toml": {"motors": {"deadman_s": 0.5}},
    "platform.toml": {"platform": {"deadman_s": 0.5}, "backend": {"reply_timeout_s": 0.25}},
    "sim.toml": {"sim": {"stage": {"link_timeout_s": 0.5}}},
}
END_STATES = ("done", "fault", "idle")
TARGET_IDLE_PCT, TARGET_RUN_PCT, TARGET_MB = 25.0, 50.0, 500.0


# --- child: one tree's stack, measured -------------------------------------------------------------
def _config_dir(root: Path, tmp: Path) -> Path:
    return config_copy(root, tmp, MARGINS)


class Sampler:
    """CPU times at the window's start and end, RSS every `period_s`, USS/PSS at the end, per process tree."""

    def __init__(self, pids: dict[str, int], period_s: float = 0.5) -> None:
        import psutil

        self.psutil = psutil
        self.procs = {n: psutil.Process(p) for n, p in pids.items()}
        self.period_s = period_s

    def _tree(self, p: Any) -> list[Any]:
        if p.pid == os.getpid():
            return [p]  # the launcher itself: its children are the services, counted on their own rows
        try:
            return [p, *p.children(recursive=True)]
        except self.psutil.Error:
            return [p]

    def _cpu(self) -> dict[str, float]:
        out = {}
        for n, p in self.procs.items():
            total = 0.0
            for q in self._tree(p):
                try:
                    t = q.cpu_times()
                    total += t.user + t.system
                except self.psutil.Error:
                    pass
            out[n] = total
        return out

    def _rss(self) -> dict[str, int]:
        out = {}
        for n, p in self.procs.items():
            total = 0
            for q in self._tree(p):
                with contextlib.suppress(self.psutil.Error):
                    total += q.memory_info().rss
            out[n] = total
        return out

    def _full(self) -> dict[str, tuple[int, int]]:
        out = {}
        for n, p in self.procs.items():
            uss = pss = 0
            for q in self._tree(p):
                try:
                    mi = q.memory_full_info()
                    uss += mi.uss
                    pss += getattr(mi, "pss", 0)
                except self.psutil.Error:
                    pass
            out[n] = (uss, pss)
        return out

    def window(self, done: threading.Event, max_s: float) -> dict[str, Any]:
        """Measure until `done` is set or `max_s` passes."""
        tt0 = time.thread_time()  # this sampler's own CPU, spent in the launcher's process: not the stack's
        c0, t0 = self._cpu(), time.monotonic()
        rss: dict[str, list[int]] = {n: [] for n in self.procs}
        while not done.wait(self.period_s) and time.monotonic() - t0 < max_s:
            for n, v in self._rss().items():
                rss[n].append(v)
        c1, t1 = self._cpu(), time.monotonic()
        own = time.thread_time() - tt0
        for n, p in self.procs.items():
            if p.pid == os.getpid():
                c1[n] -= own
        full = self._full()
        wall = t1 - t0
        mb = 1 / 2**20
        per = {n: {"cpu_pct": round(100 * (c1[n] - c0[n]) / wall, 1),
                   "rss_mb": round(mb * sum(rss[n]) / max(1, len(rss[n])), 1),
                   "rss_max_mb": round(mb * max(rss[n], default=0), 1),
                   "uss_mb": round(mb * full[n][0], 1), "pss_mb": round(mb * full[n][1], 1)} for n in self.procs}
        return {"wall_s": round(wall, 2), "services": per, "sampler_cpu_pct": round(100 * own / wall, 1)}


def child(root: Path, out: Path, idle_s: float, settle_s: float, run: bool, run_timeout_s: float) -> None:
    sys.path.insert(0, str(root))
    import services

    assert Path(services.__file__).resolve().is_relative_to(root), (services.__file__, root)
    from services.common.bus import BusConfig, open_session, request
    from services.common.keys import Keys
    from services.common.messages import decode
    from services.interfaces.task import Start, TaskReply, TaskState
    from services.stack.config import load_stack
    from services.stack.launcher import Stack

    tmp = Path(tempfile.mkdtemp(prefix="bench-stack-"))
    cfg_dir = _config_dir(root, tmp)
    ep = f"tcp/127.0.0.1:{free_port()}"
    extra = {"monitor": ["--save", str(tmp / "monitor.rrd"), "--no-serve", "--no-spawn"]}
    st = Stack(load_stack(cfg_dir), cfg_dir, "sim", tmp / "logs", ep, extra)
    result: dict[str, Any] = {"root": str(root)}
    t_up = time.monotonic()
    st.start()
    result["startup_s"] = round(time.monotonic() - t_up, 2)
    session = open_session(BusConfig(connect=[ep]))
    states: list[str] = []
    cv = threading.Condition()

    seen: list[tuple[float, str]] = []  # (monotonic time, state) at each change: where a slow run's time went

    def on_state(s: Any) -> None:
        with cv:
            states.append(decode(s.payload.to_bytes(), TaskState).state.value)
            if not seen or seen[-1][1] != states[-1]:
                seen.append((time.monotonic(), states[-1]))
            cv.notify_all()

    sub = session.declare_subscriber(Keys("swab").task_state, on_state)
    try:
        pids = {n: p.proc.pid for n, p in st.procs.items()}
        pids["router"] = os.getpid()
        sampler = Sampler(pids)
        never = threading.Event()
        never.wait(settle_s)
        result["idle"] = sampler.window(never, idle_s)
        if run:
            keys = Keys("swab")
            t_start = time.monotonic()
            rep = request(session, keys.task_cmd, Start(id=f"b-{uuid.uuid4().hex[:8]}", stamp_ns=time.time_ns(),
                                                        seq=0, sample_id="B1", patient_id="P1"), TaskReply)
            assert rep.accepted, rep.reason
            with cv:
                n0 = len(states)
            ended = threading.Event()

            def watch() -> None:
                with cv:
                    cv.wait_for(lambda: any(s not in END_STATES for s in states[n0:])
                                and states[-1] in END_STATES, run_timeout_s)
                ended.set()

            threading.Thread(target=watch, daemon=True).start()
            result["running"] = sampler.window(ended, run_timeout_s)
            result["running"]["outcome"] = states[-1] if states else "?"
            with cv:
                run = [(t, st) for t, st in seen if t >= t_start]
            result["running"]["steps_s"] = {st: round(t2 - t1, 2) for (t1, st), (t2, _) in itertools.pairwise(run)}
    finally:
        sub.undeclare()
        session.close()
        codes = st.stop()
        result["exit_codes"] = codes
        if any(c != 0 for c in codes.values()) or result.get("running", {}).get("outcome", "done") != "done":
            result["logs"] = str(tmp / "logs")  # kept: the evidence of what went wrong
            print(f"run did not end cleanly: logs kept in {tmp / 'logs'}", flush=True)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    out.write_text(json.dumps(result))


# --- parent: both trees, the table ---------------------------------------------------------------------
def measure(root: Path, args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = Path(f.name)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(root), "--out", str(out),
           "--idle-s", str(args.idle_s), "--settle-s", str(args.settle_s), "--run-timeout-s", str(args.run_timeout_s)]
    if args.no_run:
        cmd.append("--no-run")
    env = {**os.environ, "SWAB_INSECURE": "1"}
    print(f"measuring {root} ...", flush=True)
    subprocess.run(cmd, cwd=root, env=env, check=True)
    data: dict[str, Any] = json.loads(out.read_text())
    out.unlink()
    return data


def _ensure_base() -> None:
    if not BASE_WT.is_dir():
        subprocess.run(["git", "worktree", "add", str(BASE_WT), BASE_COMMIT], cwd=MAIN, check=True)


def table(res: dict[str, Any]) -> str:
    trees = [t for t in ("base", "new") if t in res]
    names: list[str] = []
    for t in trees:
        for n in res[t]["idle"]["services"]:
            if n not in names:
                names.append(n)

    def cell(t: str, win: str, n: str, field: str) -> str:
        w = res[t].get(win)
        v = w["services"].get(n, {}).get(field) if w else None
        return "-" if v is None else f"{v:.0f}" if field != "cpu_pct" else f"{v:.1f}"

    def tot(t: str, win: str, field: str) -> str:
        w = res[t].get(win)
        return "-" if not w else f"{sum(s[field] for s in w['services'].values()):.1f}" if field == "cpu_pct" \
            else f"{sum(s[field] for s in w['services'].values()):.0f}"

    cols = [("idle CPU %", "idle", "cpu_pct"), ("run CPU %", "running", "cpu_pct"),
            ("RSS MB", "idle", "rss_mb"), ("run RSS max", "running", "rss_max_mb"),
            ("USS MB", "idle", "uss_mb"), ("PSS MB", "idle", "pss_mb")]
    head = "| service | " + " | ".join(f"{c} {'/'.join(trees)}" for c, _, _ in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(" / ".join(cell(t, w, n, f) for t in trees) for _, w, f in cols) + " |")
    lines.append("| **total** | " + " | ".join(" / ".join(tot(t, w, f) for t in trees) for _, w, f in cols) + " |")
    for t in trees:
        r = res[t].get("running")
        idle = res[t]["idle"]["services"]
        pss = sum(s["pss_mb"] for s in idle.values())
        line = (f"\n{t}: idle window {res[t]['idle']['wall_s']:.1f} s, whole stack PSS {pss:.0f} MB (the bench's "
                f"sampler, not counted: {res[t]['idle'].get('sampler_cpu_pct', 0):.1f} % idle)")
        if r:
            work = sum(s["cpu_pct"] for s in r["services"].values()) * r["wall_s"] / 100
            line += (f"; run {r['wall_s']:.1f} s, outcome {r['outcome']}, {work:.0f} core-seconds for the run, "
                     f"PSS at its end {sum(s['pss_mb'] for s in r['services'].values()):.0f} MB")
            if r.get("steps_s"):  # the base tree's runs are measured the same way
                line += "\n  steps (s): " + " ".join(f"{k} {v:.1f}" for k, v in r["steps_s"].items())
        lines.append(line)
    lines.append(f"\ntargets (issue 14): idle <= {TARGET_IDLE_PCT:.0f} %, running <= {TARGET_RUN_PCT:.0f} % of a core, "
                 f"memory <= {TARGET_MB:.0f} MB")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short idle window, no procedure run")
    ap.add_argument("--idle-s", type=float, default=None, help="idle window (default 20 s, quick 8 s)")
    ap.add_argument("--settle-s", type=float, default=None, help="wait after start-up (default 5 s, quick 3 s)")
    ap.add_argument("--run-timeout-s", type=float, default=240.0)
    ap.add_argument("--no-run", action="store_true", help="idle only")
    ap.add_argument("--only", choices=["base", "new"], default=None, help="measure one tree")
    ap.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.idle_s = args.idle_s or (8.0 if args.quick else 20.0)
    args.settle_s = args.settle_s if args.settle_s is not None else (3.0 if args.quick else 5.0)
    args.no_run = args.no_run or args.quick
    if args.child is not None:
        child(args.child.resolve(), args.out, args.idle_s, args.settle_s, not args.no_run, args.run_timeout_s)
        return 0
    res: dict[str, Any] = {"baseline_commit": BASE_COMMIT, "quick": args.quick, "cores": os.cpu_count(),
                           "load_before": os.getloadavg()}
    if args.only != "new":
        _ensure_base()
        res["base"] = measure(BASE_WT, args)
    if args.only != "base":
        res["new"] = measure(MAIN, args)
    res["load_after"] = os.getloadavg()
    print(table(res))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=1))
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
