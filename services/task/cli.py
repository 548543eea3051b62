"""`swab run|pause|resume|abort|confirm|retreat|rearm|swab-out|refill|status|estop|ledger`: operate the task
runner. `swab ledger` reads the local ledger (the one place with patient ids); `swab ledger forget` deletes a
run's personal data (services/task/forget.py)."""

from __future__ import annotations

import argparse
import sys
import time
import uuid
from pathlib import Path

import zenoh

from services.common.bus import BusConfig, RequestError, open_session, publisher_options, request
from services.common.keys import Keys
from services.common.messages import decode, encode
from services.interfaces.safety import EStop
from services.interfaces.task import (
    Abort,
    ClearSwab,
    Confirm,
    Pause,
    Rearm,
    Refill,
    Resume,
    Retreat,
    Start,
    Status,
    TaskReply,
    TaskState,
    TaskStateName,
)

from . import forget
from .clear import clear_latches
from .ledger import Ledger

TERMINAL = {TaskStateName.DONE, TaskStateName.FAULT, TaskStateName.IDLE}
ESTOP_REPEAT_S = 1.0
ESTOP_PERIOD_S = 0.02


def _common(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="router endpoint (default from configs/zenoh/client.json5)")
    ap.add_argument("--prefix", default="swab")
    ap.add_argument("--timeout", type=float, default=5.0, help="reply timeout, s")


def publish_estop(session: zenoh.Session, keys: Keys, reason: str, repeat_s: float = ESTOP_REPEAT_S) -> int:
    """Publish the e-stop every ESTOP_PERIOD_S for `repeat_s` (at least once); returns how many were sent.

    One sample reaches only who is connected at that instant; the devices latch on the first they get,
    so the repeats cost nothing and cover a short cut-off."""
    pub = session.declare_publisher(keys.safety_estop, **publisher_options(keys.safety_estop, keys.prefix))
    try:
        n, t0 = 0, time.monotonic()
        while True:
            pub.put(encode(EStop(stamp_ns=time.time_ns(), seq=n, source="cli", reason=reason[:1024])))
            n += 1
            if time.monotonic() - t0 + ESTOP_PERIOD_S > repeat_s:
                return n
            # A CLI, not a control loop: pacing by sleep is enough here.
            time.sleep(max(0.0, t0 + n * ESTOP_PERIOD_S - time.monotonic()))
    finally:
        pub.undeclare()


def _rid() -> str:
    return f"cli-{uuid.uuid4().hex[:12]}"


def _send(session: zenoh.Session, keys: Keys, cmd: object, timeout: float) -> TaskReply:
    return request(session, keys.task_cmd, cmd, TaskReply, timeout_s=timeout)  # type: ignore[arg-type]


def _bar(st: TaskState, width: int = 30) -> str:
    filled = round(st.progress * width)
    extra = " (paused)" if st.paused else (" (confirm with `swab confirm`)" if st.waiting_confirm else "")
    return (f"\r[{'#' * filled}{'.' * (width - filled)}] {st.step}/{st.n_steps} {st.state.value:<14}"
            f" {st.elapsed_s:6.1f} s{extra}   ")


def follow(session: zenoh.Session, keys: Keys, run_id: str | None, timeout_s: float) -> TaskState | None:
    """Show progress until the run ends; returns its last state (None on timeout)."""
    import queue

    q: queue.Queue[TaskState] = queue.Queue()

    def on_state(s: zenoh.Sample) -> None:
        try:
            q.put(decode(s.payload.to_bytes(), TaskState))
        except Exception:
            return

    sub = session.declare_subscriber(keys.task_state, on_state)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            try:
                st = q.get(timeout=1.0)
            except queue.Empty:
                continue
            if run_id is not None and st.run_id != run_id:
                continue
            sys.stdout.write(_bar(st))
            sys.stdout.flush()
            if st.state in TERMINAL and st.step != 1:
                sys.stdout.write("\n")
                return st
        return None
    finally:
        sub.undeclare()


def _ledger(args: argparse.Namespace) -> int:
    if not Path(args.db).exists():
        sys.stderr.write(f"swab ledger: no ledger at {args.db}\n")
        return 1
    lg = Ledger(args.db)
    try:
        if args.ledger_cmd == "forget":
            return _forget(lg, args.run_ids, args.yes)
        print(f"{'run':<34} {'sample':<12} {'patient':<12} {'ref':<18} {'slot':<4} {'tube':<6} {'step':<14} "
              f"{'outcome':<11} reason")
        for r in lg.runs(args.limit):
            slot = "-" if r.slot is None else str(r.slot)
            patient = "(forgotten)" if r.forgotten_ns is not None else r.patient_id
            print(f"{r.run_id:<34} {r.sample_id:<12} {patient:<12} {r.patient_ref or '-':<18} {slot:<4} "
                  f"{r.tube_id or '-':<6} {r.step:<14} {r.outcome:<11} {r.failure_reason or ''}")
    finally:
        lg.close()
    return 0


def _forget(lg: Ledger, run_ids: list[str], yes: bool) -> int:
    try:
        plan = forget.plan(lg, run_ids)
    except forget.ForgetError as exc:
        sys.stderr.write(f"swab ledger forget: {exc}; nothing was deleted\n")
        return 1
    if not yes:
        print("would:\n  " + "\n  ".join(plan.lines()) + "\npass --yes to do it (it cannot be undone)")
        return 2
    try:
        clean = forget.apply(lg, plan, time.time_ns())
    except OSError as exc:
        sys.stderr.write(f"swab ledger forget: {exc}; the ledger rows are unchanged, run it again\n")
        return 1
    print("done:\n  " + "\n  ".join(plan.lines()))
    if not clean:
        print(f"note: {lg.path}-wal may still hold the old values (a reader was busy): run this again when the "
              "task runner is idle or stopped")
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="swab", description="Operate the task runner.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="start a procedure and follow it to the end")
    run.add_argument("procedure")
    run.add_argument("--sample", required=True)
    run.add_argument("--patient", required=True)
    run.add_argument("--max-time", type=float, default=600.0)
    for name, text in (("pause", "finish the current motion segment, then hold"), ("resume", "go on after a pause"),
                       ("confirm", "pass the operator's gate in front of the mouth (only while it waits)"),
                       ("retreat", "after a fault with the swab in the mouth (devices cleared): withdraw it slowly"),
                       ("status", "the runner's state, the swab and the inventory")):
        sub.add_parser(name, help=text)
    ra = sub.add_parser("rearm", help="after the e-stop source was released: clear every device's latch "
                                      "(safety/clear), then leave fault for idle (only with the swab out)")
    ra.add_argument("--reason", default="operator re-arm", help="why, for the devices' events (<= 256 chars)")
    rf = sub.add_parser("refill", help="the holder and the rack were reloaded: slots full, tubes free again")
    rf.add_argument("--slots", type=int, nargs="*", help="only these holder slots (default: all)")
    rf.add_argument("--tubes", nargs="*", help="only these tubes (default: all)")
    so = sub.add_parser("swab-out", help="after a restart of the runner held an interrupted run: the operator "
                                         "confirms the swab is out of the patient's mouth (recorded in the ledger)")
    so.add_argument("--confirm", required=True, metavar="TEXT", help="who checked, and what (3-256 characters)")
    ab = sub.add_parser("abort")
    ab.add_argument("--reason", default="operator abort")
    es = sub.add_parser("estop", help="publish an e-stop every 20 ms for about 1 s (every actuator latches the "
                                      "first one it gets, until `swab rearm`; the repeats reach a device that "
                                      "was cut off at the first one: a router restarting, a frozen process)")
    es.add_argument("--reason", default="operator e-stop")
    es.add_argument("--repeat-s", type=float, default=ESTOP_REPEAT_S, help="keep publishing this long, s")
    led = sub.add_parser("ledger", help="list the sample ledger (with the patient ids: it is the only place "
                                        "that has them); `swab ledger forget` deletes a run's personal data")
    led.add_argument("--db", default="runs/ledger.sqlite")
    led.add_argument("--limit", type=int, default=50)
    fg = led.add_subparsers(dest="ledger_cmd").add_parser(
        "forget", help="delete runs' recordings (their run directory) and clear their patient in the ledger; "
                       "the rows stay as the samples' record")
    fg.add_argument("run_ids", nargs="+", metavar="RUN_ID")
    fg.add_argument("--yes", action="store_true", help="do it (without: only say what would be deleted)")
    fg.add_argument("--db", default=argparse.SUPPRESS, help="the ledger (default runs/ledger.sqlite)")
    for p in sub.choices.values():
        if p is not led:
            _common(p)
    args = ap.parse_args(argv)

    if args.cmd == "ledger":
        return _ledger(args)

    keys = Keys(args.prefix)
    session = open_session(BusConfig(prefix=args.prefix, connect=args.connect))
    try:
        now = time.time_ns()
        if args.cmd == "estop":
            n = publish_estop(session, keys, args.reason, args.repeat_s)
            print(f"e-stop published ({n} times over {args.repeat_s:g} s)")
            return 0
        if args.cmd == "rearm":
            cleared, lines = clear_latches(session, keys, args.reason, args.timeout)
            print("clear (safety/clear):\n" + "\n".join(lines))
            if not cleared:
                sys.stderr.write("swab rearm: a device did not clear its latch: not re-armed\n")
                return 1
        cmds = {"pause": Pause, "resume": Resume, "confirm": Confirm, "rearm": Rearm, "status": Status,
                "retreat": Retreat}
        if args.cmd == "run":
            cmd: object = Start(id=_rid(), stamp_ns=now, seq=0, procedure=args.procedure, sample_id=args.sample,
                                patient_id=args.patient)
        elif args.cmd == "abort":
            cmd = Abort(id=_rid(), stamp_ns=now, seq=0, reason=args.reason)
        elif args.cmd == "swab-out":
            cmd = ClearSwab(id=_rid(), stamp_ns=now, seq=0, confirmation=args.confirm)
        elif args.cmd == "refill":
            cmd = Refill(id=_rid(), stamp_ns=now, seq=0, slots=args.slots, tubes=args.tubes)
        else:
            cmd = cmds[args.cmd](id=_rid(), stamp_ns=now, seq=0)
        try:
            rep = _send(session, keys, cmd, args.timeout)
        except RequestError as exc:
            sys.stderr.write(f"swab {args.cmd}: {exc}\n")
            return 1
        if not rep.accepted:
            sys.stderr.write(f"swab {args.cmd}: rejected: {rep.reason}\n")
            return 1
        st = rep.state
        if args.cmd != "run":
            print(f"{args.cmd}: accepted{' (' + rep.reason + ')' if rep.reason else ''}; state {st.state.value}"
                  f"{' - ' + st.last_error if st.last_error else ''}")
            if args.cmd == "status":
                print(f"swab in the mouth: {'maybe' if st.swab_in_mouth else 'no'}; slots full {st.slots_full}; "
                      f"tubes free {st.tubes_free}")
            return 0
        print(f"run {st.run_id}: sample {args.sample}, patient {st.patient_ref} (the ledger links the two)")
        final = follow(session, keys, st.run_id, args.max_time)
        if final is None:
            sys.stderr.write("swab run: no end of the run within --max-time\n")
            return 1
        outcome = "success" if final.state == TaskStateName.DONE else "failed"
        print(f"run {final.run_id}: {outcome} in {final.elapsed_s:.1f} s"
              f"{' - ' + final.last_error if final.last_error else ''}")
        return 0 if final.state == TaskStateName.DONE else 1
    finally:
        session.close()
