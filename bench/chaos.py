"""Fault-injection matrix: every service and the router, killed or frozen at every step of the procedure.

  .venv/bin/python bench/chaos.py --quick                 # every target killed during `sample`
  .venv/bin/python bench/chaos.py --targets motors,router --modes freeze --steps sample,retract
  .venv/bin/python bench/chaos.py                         # the whole matrix (targets x 2 modes x 9 steps)

Each case runs a fresh stack (the router and every service of configs/stack.toml as separate processes,
the tests' fast procedure), starts a run, and when the run has entered the step and an actuator moves in
it (or `--moving-wait` passed) SIGKILLs or SIGSTOPs the target. After `--hold` seconds a killed target is
restarted and a frozen one gets SIGCONT; the bench waits for every token and for the runner to settle.

Measured (on the bench's own session, connected to the router):
- the time from the fault (the bench's wall clock just before the signal) to the stamp of the first
  state at rest of the arm (motors/state) and of the stage (base/state from the platform service, else the
  simulator's stage truth on sim/world): every service stamps with the same host's wall clock;
- whether the actuator moved again afterwards, and the suction pump before and after (it must not change);
- when the router itself is the target the bus is gone during the hold: the stop times then come from the
  motors' and the platform's own logs (`<motion> <id> done: <reason>` lines, local wall time in ms);
- the task's final state, the ledger row of the run (sqlite), and whether the operator's recovery works:
  clear_fault on motors, stage and suction, `retreat` when the swab may be in the mouth, `rearm`, and a
  second run to its end.
The baseline is a run without a fault in the same invocation. JSON goes to bench/results/chaos.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sqlite3
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from chaos_observe import Observer, log_stops, stop_time  # noqa: E402
from chaos_stack import ROUTER, ChaosStack  # noqa: E402

from services.stack.config import load_stack  # noqa: E402

STEPS = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release", "home"]
MODES = ["kill", "freeze"]
ENDS = ("done", "fault", "idle")


def stack_targets() -> list[str]:
    cfg = load_stack(ROOT / "configs")
    return [s.name for s in cfg.stack.services if "sim" in s.backends] + [ROUTER]


def ledger(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    with sqlite3.connect(path) as db:
        db.row_factory = sqlite3.Row
        return [dict(r) for r in db.execute("SELECT run_id, sample_id, step, outcome, failure_reason FROM runs "
                                            "ORDER BY start_ns")]


def start_run(obs: Observer, sample: str) -> tuple[bool, str]:
    ok, rep = obs.query(obs.keys.task_cmd, {"cmd": "start", "sample_id": sample, "patient_id": "P1"})
    if not ok or not rep.get("accepted", False):
        return False, str(rep.get("reason") or rep.get("error"))
    return True, ""


def wait_end(obs: Observer, mark: int, timeout_s: float) -> str:
    """The run started after event `mark` ends: its end state (done / fault / idle), or `timeout (<state>)`.

    Ended: the transitions since `mark` went through preflight to an end state, or the task states since
    the call went through a running state to an end state (an event published while the router was down
    is lost; the state is published again every half second).
    """
    t0 = time.time_ns()

    def by_state() -> str | None:
        states = [d.get("state") for d in obs.task[-400:] if d["_rx"] >= t0]
        running = [i for i, st in enumerate(states) if st not in ENDS]
        return states[-1] if running and states[-1] in ENDS and running[-1] < len(states) - 1 else None

    def by_event() -> str | None:
        t = obs.transitions(mark)
        return t[-1] if "preflight" in t and t[-1] in ENDS else None

    if obs.wait(lambda: by_event() or by_state(), timeout_s):
        return str(by_event() or by_state())
    return f"timeout ({obs.task_now().get('state')})"


def reason(ok: bool, rep: dict[str, Any]) -> str:
    return "ok" if ok and rep.get("accepted", True) else str(rep.get("reason") or rep.get("error"))


def recover(obs: Observer, stack: ChaosStack, a: argparse.Namespace, run_timeout_s: float) -> dict[str, Any]:
    """The operator's way back: clear every latch, withdraw if needed, re-arm, and a new run to its end."""
    k = obs.keys
    out: dict[str, Any] = {}
    clears: dict[str, str] = {}
    for name, key in (("motors", k.motors_cmd), ("stage", k.base_cmd), ("suction", k.tool_suction_cmd)):
        ok, rep = obs.query(key, {"cmd": "clear_fault", "client": "bench"})
        clears[name] = "ok" if ok else rep.get("error", {}).get("code", "?")
    out["clear_fault"] = clears

    def command(cmd: str) -> str:
        mark = obs.marks()["events"]
        ok, rep = obs.query(k.task_cmd, {"cmd": cmd})
        out[cmd] = reason(ok, rep)
        if out[cmd] == "ok":
            obs.quiet_end(mark, a.quiet, run_timeout_s)
        return out[cmd]

    if obs.task_now().get("state") == "fault":
        if obs.task_now().get("swab_in_mouth"):
            command("retreat")
        if command("rearm") != "ok" and "retreat" in out["rearm"]:
            command("retreat")  # the runner knows better than its last state said: withdraw, then again
            command("rearm")
    mark = obs.marks()["events"]
    ok, why = start_run(obs, "S2")
    if not ok:
        out.update(run2="refused", run2_reason=why)
        return out
    out["run2"] = wait_end(obs, mark, run_timeout_s)
    out["run2_error"] = obs.task_now().get("last_error")
    rows = ledger(stack.ledger)
    out["run2_ledger"] = rows[-1] if len(rows) >= 2 else None
    return out


def inject(stack: ChaosStack, target: str, mode: str) -> None:
    if mode == "kill":
        stack.kill(target)
    else:
        stack.freeze(target)


def restore(stack: ChaosStack, target: str, mode: str) -> None:
    if mode == "kill":
        stack.restart(target)
    else:
        stack.thaw(target)


def run_case(tmp: Path, target: str | None, mode: str | None, step: str | None, a: argparse.Namespace,
             run_timeout_s: float) -> dict[str, Any]:
    row: dict[str, Any] = {"target": target or "-", "mode": mode or "-", "step": step or "-"}
    t0 = time.monotonic()
    stack = ChaosStack(tmp)
    obs: Observer | None = None
    try:
        stack.start_all()
        obs = Observer(stack.endpoint, stack.prefix)
        if not obs.wait(lambda: set(stack.names) <= obs.alive, a.start_timeout):
            row["error"] = f"not alive: {sorted(set(stack.names) - obs.alive)}"
            return row
        row["stack_up_s"] = time.monotonic() - t0
        mark = obs.marks()["events"]
        ok, why = start_run(obs, "S1")
        if not ok:
            row["error"] = f"start refused: {why}"
            return row
        t_run = time.monotonic()
        if target is None:  # the baseline: one run without a fault
            row["final"] = wait_end(obs, mark, run_timeout_s)
            row["run_s"] = time.monotonic() - t_run
            row["transitions"] = obs.transitions(mark)
            rows = ledger(stack.ledger)
            row["ledger"] = rows[-1] if rows else None
            return row
        assert mode is not None and step is not None
        obs.wait(lambda: step in obs.transitions(mark) or (obs.transitions(mark) or ["-"])[-1] in ENDS,
                 run_timeout_s)
        if step not in obs.transitions(mark):
            row["error"] = f"step not reached: {obs.transitions(mark)}: {obs.task_now().get('last_error')}"
            return row
        obs.wait(lambda: obs.moving_now() or obs.transitions(mark)[-1] != step, a.moving_wait)
        step_at = obs.transitions(mark)[-1]
        pump0 = obs.suction[-1][2].get("pump_on") if obs.suction else None
        t_f = time.time_ns()
        inject(stack, target, mode)
        row["at_fault"] = {"step": step_at, "moving": obs.moving_now(), "run_s": time.monotonic() - t_run}
        time.sleep(a.hold)  # the fault's duration: a deliberate hold, not a synchronisation
        restore(stack, target, mode)
        t_r = time.time_ns()
        row["alive_again"] = bool(obs.wait(lambda: set(stack.names) <= obs.alive, a.start_timeout))
        # Back on the bus: the first state of each actuator's publisher received after the restore.
        row["resumed_ms"] = {"motors": obs.fresh_ms(obs.motors, t_r, 10.0)}
        if obs.base or "platform" in stack.names:
            row["resumed_ms"]["platform"] = obs.fresh_ms(obs.base, t_r, 10.0)
        # Settled: the runner's last transition is an end state and stays so for --quiet seconds; a runner
        # that was itself restarted only publishes its state (idle, its dead predecessor's row interrupted).
        if target == "task" and mode == "kill":
            events_at = obs.marks()["events"]
            obs.wait(lambda: any(d["_rx"] >= t_r for d in obs.task), a.settle_timeout)
            state = obs.task_now().get("state")
            end = state if state in ENDS else obs.quiet_end(events_at, a.quiet, a.settle_timeout, t_r)
        else:
            end = obs.quiet_end(mark, a.quiet, a.settle_timeout, t_r)
        t_end = time.time_ns()
        final = obs.task_now()
        row["final"] = {"state": final.get("state"), "error": final.get("last_error"),
                        "unsettled": end is None, "settle_s": (t_end - t_r) / 1e9}
        row["arm"] = stop_time(obs.motors, t_f, t_end)
        # The stage as its device reports it (base/state: the platform service) and as the simulator's
        # truth (sim/world) has it: the truth still shows a stage whose own service is down.
        base_src = "base/state" if obs.base else "sim/world"
        row["stage"] = {"source": base_src, **stop_time(obs.base if obs.base else obs.world_base, t_f, t_end),
                        "last_state": {x: obs.last_base.get(x) for x in ("status", "moving", "velocity_mm_s")}}
        row["stage_truth"] = stop_time(obs.world_base, t_f, t_end)
        if target == "platform" and obs.world_base:
            # The stage's own service is down: only the simulator's stage controller knows when it stopped.
            row["stage"] = {**row["stage_truth"], "source": "sim/world", "device": row["stage"]}
        row["arm"]["last_state"] = {x: obs.last_motors.get(x) for x in ("status", "fault", "estop_ns")}
        row["estops_ms"] = [round((t - t_f) / 1e6, 1) for t in obs.estops if t >= t_f]
        row["at_fault"]["moving"] = row["arm"]["moving_at_fault"] or row["stage"]["moving_at_fault"]
        if target == ROUTER:
            # The bus was down: a state after the restore only bounds the stop. The services' own logs
            # say when each motion ended (motors, and the platform when it is in the stack).
            row["log_stops"] = {}
            for part, name in (("arm", "motors"), ("stage", "platform")):
                if name not in stack.names:  # the simulator's stage logs nothing: the bus bounds it
                    row[part]["upper_bound"] = row[part]["moving_at_fault"]
                    continue
                stops = [x for x in log_stops(stack.log_paths(name), t_f, t_end) if x["ms"] >= 0]
                row["log_stops"][part] = stops
                row[part]["stop_ms_bus"] = row[part]["stop_ms"]
                row[part]["stop_ms"] = stops[0]["ms"] if stops else (None if row[part]["moving_at_fault"] else 0.0)
                row[part]["source"] = f"{name} log"
        after = [d for s, _rx, d in obs.suction if s >= t_f]
        row["suction"] = {"pump_before": pump0, "pump_after": after[-1].get("pump_on") if after else None,
                          "pump_changed": any(d.get("pump_on") != pump0 for d in after) if pump0 is not None else None,
                          "estop_latched": any(d.get("estop") for d in after)}
        rows = ledger(stack.ledger)
        row["ledger"] = rows[0] if rows else None
        row["recovery"] = recover(obs, stack, a, run_timeout_s)
        return row
    except Exception as exc:  # a broken case is a row with its error, never the end of the matrix
        row["error"] = f"{type(exc).__name__}: {exc}"
        return row
    finally:
        if obs is not None:
            obs.close()
        row["exit_codes"] = stack.stop_all()
        row["case_s"] = time.monotonic() - t0


def all_stopped_ms(row: dict[str, Any]) -> float | None:
    """The later of the arm's and the stage's stop times (None: one of them is unknown)."""
    times = [row.get(part, {}).get("stop_ms") for part in ("arm", "stage")]
    return None if any(t is None for t in times) else max(t for t in times if t is not None)


def fmt_ms(v: float | None) -> str:
    return "?" if v is None else f"{v:.0f}"


def table(rows: list[dict[str, Any]]) -> str:
    head = ["target", "mode", "step", "at fault", "arm ms", "stage ms", "all ms", "moved again", "pump kept",
            "final task", "ledger", "re-arm + run 2", "case s"]
    lines = []
    for r in rows:
        if "error" in r:
            lines.append([r["target"], r["mode"], r["step"], "-", "-", "-", "-", "-", "-", r["error"][:60], "-", "-",
                          f"{r.get('case_s', 0):.0f}"])
            continue
        at = r.get("at_fault", {})
        fin = r.get("final", {})
        if fin.get("state") == "done":  # a service the run does not need: the run went on to its end
            led = r.get("ledger") or {}
            lines.append([r["target"], r["mode"], r["step"], at.get("step", "-"), "run went on", "-", "-", "-", "-",
                          "done", f"{led.get('outcome', '-')}/{led.get('step', '-')}",
                          f"{r.get('recovery', {}).get('rearm', '-')}, {r.get('recovery', {}).get('run2', '-')}",
                          f"{r.get('case_s', 0):.0f}"])
            continue
        led = r.get("ledger") or {}
        rec = r.get("recovery", {})
        su = r.get("suction", {})
        again = [p for p in ("arm", "stage") if r.get(p, {}).get("moved_again")]
        src = " (log)" if "log" in r.get("arm", {}).get("source", "") else ""
        src += " (no state)" if r.get("arm", {}).get("states_after") == 0 else ""
        moving = [p for p in ("arm", "stage") if r.get(p, {}).get("moving_at_fault")]
        stage = r.get("stage", {})
        stage_ms = ("<=" if stage.get("upper_bound") else "") + fmt_ms(stage.get("stop_ms")) \
            + (" (log)" if "log" in stage.get("source", "") else "")
        if stage.get("source") == "sim/world" and "device" in stage:
            stage_ms += " (sim truth)"
        lines.append([
            r["target"], r["mode"], r["step"], f"{at.get('step', '-')} ({'+'.join(moving) or 'at rest'})",
            fmt_ms(r.get("arm", {}).get("stop_ms")) + src,
            stage_ms,
            fmt_ms(all_stopped_ms(r)), ",".join(again) or "no",
            "?" if su.get("pump_changed") is None else ("no" if su["pump_changed"] else "yes")
            + (" (sim reset)" if r["target"] == "sim" and su["pump_changed"] else ""),
            f"{fin.get('state')}{' (unsettled)' if fin.get('unsettled') else ''}",
            f"{led.get('outcome', '-')}/{led.get('step', '-')}",
            f"{rec.get('rearm', '-')[:28]}, {rec.get('run2', '-')}", f"{r.get('case_s', 0):.0f}"])
    w = [max(len(str(x)) for x in col) for col in zip(head, *lines, strict=True)]
    out = ["  ".join(f"{h:<{n}}" for h, n in zip(head, w, strict=True))]
    out += ["  ".join(f"{x!s:<{n}}" for x, n in zip(ln, w, strict=True)) for ln in lines]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    targets = stack_targets()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", default=",".join(targets), help=f"comma-separated, of {targets}")
    ap.add_argument("--modes", default=",".join(MODES), help="kill (SIGKILL), freeze (SIGSTOP, SIGCONT after --hold)")
    ap.add_argument("--steps", default=",".join(STEPS), help=f"comma-separated, of {STEPS}")
    ap.add_argument("--quick", action="store_true", help="every target, kill, at sample (overrides the filters)")
    ap.add_argument("--hold", type=float, default=3.0, help="s between the fault and the restart / SIGCONT")
    ap.add_argument("--moving-wait", type=float, default=5.0, help="s in the step to wait for a motion to hit")
    ap.add_argument("--settle-timeout", type=float, default=90.0, help="s for the runner to settle after the fault")
    ap.add_argument("--quiet", type=float, default=2.0, help="s without a transition that count as settled")
    ap.add_argument("--start-timeout", type=float, default=90.0, help="s for every service token")
    ap.add_argument("--no-baseline", action="store_true", help="skip the fault-free run")
    ap.add_argument("--keep", action="store_true", help="keep every case's directory (configs, logs, ledger)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "chaos.json"))
    a = ap.parse_args(argv)
    tsel = targets if a.quick else a.targets.split(",")
    msel = ["kill"] if a.quick else a.modes.split(",")
    ssel = ["sample"] if a.quick else a.steps.split(",")
    for sel, known, what in ((tsel, targets, "target"), (msel, MODES, "mode"), (ssel, STEPS, "step")):
        bad = [x for x in sel if x not in known]
        if bad:
            ap.error(f"unknown {what}(s) {bad}; known: {known}")
    cases = [(t, m, s) for t in tsel for m in msel for s in ssel]
    base_dir = Path(tempfile.mkdtemp(prefix="swab-chaos-"))
    print(f"{len(cases)} case(s); case directories under {base_dir}", flush=True)
    rows: list[dict[str, Any]] = []
    baseline: dict[str, Any] | None = None  # the fault-free run
    run_timeout = 300.0
    if not a.no_baseline:
        baseline = run_case(base_dir / "baseline", None, None, None, a, run_timeout)
        print(f"baseline: {baseline.get('final')} in {baseline.get('run_s', 0):.1f} s "
              f"(stack up {baseline.get('stack_up_s', 0):.1f} s, case {baseline['case_s']:.0f} s)", flush=True)
        if baseline.get("final") == "done":
            run_timeout = max(120.0, 3.0 * baseline["run_s"])
    for i, (t, m, s) in enumerate(cases):
        d = base_dir / f"{i:03d}-{t}-{m}-{s}"
        r = run_case(d, t, m, s, a, run_timeout)
        rows.append(r)
        print(table([r]).splitlines()[-1], flush=True)
        problem = "error" in r or r.get("recovery", {}).get("run2") != "done"
        if not a.keep and not problem:
            shutil.rmtree(d, ignore_errors=True)
        else:
            r["dir"] = str(d)
    print()
    print(table(rows))
    per_case = sum(r.get("case_s", 0.0) for r in rows) / max(len(rows), 1)
    full = len(targets) * len(MODES) * len(STEPS)
    est = {"cases_full_matrix": full, "mean_case_s": per_case, "full_matrix_h": full * per_case / 3600.0}
    print(f"\nfull matrix: {full} cases x {per_case:.0f} s mean case time = {est['full_matrix_h']:.1f} h on this "
          "machine (each case: a fresh stack, a run to the step, the fault, recovery and a second run)")
    out = {"machine": {"python": platform.python_version(), "platform": platform.platform()},
           "args": vars(a), "method": __doc__, "baseline": baseline, "cases": rows, "estimate": est}
    for r in rows:
        r["all_stopped_ms"] = all_stopped_ms(r) if "error" not in r else None
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1, default=str))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
