"""`make demo`: the simulated stack runs the whole sampling procedure, recorded to runs/<run-id>/."""

from __future__ import annotations

import argparse
import json
import logging
import socket
import sys
import time
import tomllib
import uuid
from dataclasses import asdict
from pathlib import Path

import tomli_w

from services.common import tls
from services.common.bus import BusConfig, BusError, RequestError, open_session, request
from services.common.config import ConfigError, setup_logging
from services.common.keys import Keys
from services.common.pki import PkiError
from services.console.follow import follow, outcome
from services.console.progress import RunDisplay
from services.interfaces.task import Refill, Start, TaskReply, TaskStateName
from services.record.recorder import Recorder
from services.stack.config import load_stack
from services.stack.launcher import Stack, StackError
from services.stack.up import prepare_security
from services.task.ledger import Ledger

log = logging.getLogger("demo")

# The patient `make demo` shows (issue 15): the simulator's moving head, +-5 mm at 0.3 Hz on every axis with the
# default drift and flinches (docs/sim.md), the compliant pharyngeal wall and the load cell. Handed to the
# simulator as --set overrides, so configs/ stays a still patient (recordings and replays of it keep passing).
HEAD_MOTION = {
    "sim.patient.motion.enabled": "true",
    "sim.patient.motion.amplitude_mm": "[5.0, 5.0, 5.0]",
    "sim.patient.motion.frequency_hz": "[0.3, 0.3]",
    "sim.patient.wall.enabled": "true",
    "sim.force_sensor.enabled": "true",
}


def regulated_procedure(config_dir: str, out: Path) -> Path:
    """The procedure of `config_dir` with the force-regulated sampling ([sample] mode = "regulated"), written to
    `out`: a moving patient is sampled by the force loop (docs/task-machine.md "Regulated sampling"), a still one
    by configs/ as they are (the guarded sampling its recordings hold)."""
    task = tomllib.loads((Path(config_dir) / "task.toml").read_text())
    src = Path(task["task"]["procedure"])
    data = tomllib.loads(src.read_text())
    data.setdefault("sample", {})["mode"] = "regulated"
    path = out / "procedure.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def sim_args(head_motion: bool, seed: int) -> list[str]:
    """The simulator's extra arguments: the moving patient (seeded) or none (configs/ as they are)."""
    if not head_motion:
        return []
    sets = {**HEAD_MOTION, "sim.patient.motion.seed": str(seed), "sim.force_sensor.seed": str(seed)}
    return [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="swab demo", description=__doc__)
    ap.add_argument("--config", default="configs", metavar="DIR", help="configuration set (default configs)")
    ap.add_argument("--out", default="runs", help="parent of the run directory (default runs)")
    ap.add_argument("--sample", default=None, help="sample id (default demo-<time>)")
    ap.add_argument("--patient", default="demo-patient", help="patient id (kept only in the ledger)")
    ap.add_argument("--max-time", type=float, default=600.0, help="give up after this many seconds")
    ap.add_argument("--insecure", action="store_true",
                    help="plain TCP without authentication or access control (development only)")
    ap.add_argument("--serve", action="store_true", help="also serve the live Rerun stream on 127.0.0.1:9877")
    ap.add_argument("--head-motion", choices=["on", "off"], default="on",
                    help="the simulated patient moves (+-5 mm at 0.3 Hz, drift, flinches; default on) or holds still")
    ap.add_argument("--motion-seed", type=int, default=0, help="the head motion's and load cell's seed (default 0)")
    args = ap.parse_args(argv)
    setup_logging("WARNING")

    # The run's directory; the run itself is named by the task runner (its id, printed at start and end).
    dir_id = time.strftime("%Y%m%d-%H%M%S") + "-" + uuid.uuid4().hex[:4]
    out = (Path(args.out) / dir_id).absolute()  # printed: the operator may be anywhere (swab runs in the project)
    out.mkdir(parents=True)
    ledger_path = (Path(args.out) / "ledger.sqlite").absolute()
    rrd, mcap = out / "monitor.rrd", out / "session.mcap"
    extra = {
        "monitor": ["--save", str(rrd), "--recording-id", dir_id, *(["--serve"] if args.serve else [])],
        "task": ["--set", f"task.ledger={ledger_path}", "--set", f"task.recording={mcap}",
                 *(["--set", f"task.procedure={regulated_procedure(args.config, out)}"]
                   if args.head_motion == "on" else [])],
        "sim": sim_args(args.head_motion == "on", args.motion_seed),
    }
    try:
        cfg = load_stack(args.config)
    except ConfigError as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 2
    if args.insecure:
        cfg.bus.insecure = True
    try:
        prepare_security(cfg.bus)  # secure by default: the local PKI is made on first use
    except (PkiError, OSError) as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 2
    endpoint = tls.endpoint_for(f"tls/127.0.0.1:{_free_port()}", cfg.bus.insecure)
    keys = Keys(cfg.bus.prefix)
    stack = Stack(cfg, args.config, "sim", out / "logs", endpoint, extra)
    t0 = time.monotonic()
    final = None
    try:
        print(f"demo: starting {', '.join(stack.names)} on an embedded router at {endpoint} (output in {out}/) ...")
        if args.head_motion == "on":
            print(f"demo: the patient's head moves (+-5 mm at 0.3 Hz, seed {args.motion_seed}; "
                  "--head-motion off: still)")
        stack.start()
        print(f"stack up in {time.monotonic() - t0:.1f} s; recording to {mcap}")
        bus = BusConfig(prefix=cfg.bus.prefix, connect=[endpoint], pki=cfg.bus.pki, insecure=cfg.bus.insecure)
        # Two identities, as on a real cell: the operator's console starts and follows the run, the recorder
        # (its own certificate: it may read everything and command nothing) writes the session.
        session = open_session(bus, "operator")
        try:
            rec_session = open_session(bus, "recorder")
        except BusError:
            session.close()
            raise
        try:
            with Recorder(rec_session, mcap, prefix=cfg.bus.prefix):
                # The simulator starts every stack with a stocked station (a full holder, free tubes), while the
                # ledger remembers the slots and tubes earlier demos used: tell the runner the station was
                # reloaded, as an operator does (`swab refill`), so the inventory matches the simulated world.
                rf = request(session, keys.task_cmd, Refill(id=f"demo-{dir_id}-refill", stamp_ns=time.time_ns(),
                                                            seq=0), TaskReply)
                if not rf.accepted:
                    print(f"demo: refill rejected: {rf.reason}", file=sys.stderr)
                    return 1
                sample = args.sample or f"demo-{dir_id}"
                rep = request(session, keys.task_cmd, Start(id=f"demo-{dir_id}", stamp_ns=time.time_ns(), seq=1,
                                                            sample_id=sample, patient_id=args.patient), TaskReply)
                if not rep.accepted:
                    print(f"demo: start rejected: {rep.reason}", file=sys.stderr)
                    return 1
                print(f"run {rep.state.run_id}: sample {sample}, patient {rep.state.patient_ref}")
                t_run = time.monotonic()
                with RunDisplay() as display:
                    final = follow(session, keys, rep.state.run_id, args.max_time, display)
                wall = time.monotonic() - t_run
        finally:
            rec_session.close()
            session.close()
    except (StackError, RequestError, BusError) as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 1
    finally:
        stack.stop()
    if final is None:
        print(f"demo: the run did not end within {args.max_time:.0f} s (logs in {out / 'logs'})", file=sys.stderr)
        return 1
    ledger = Ledger(ledger_path)
    try:
        row = ledger.get(final.run_id or "")
    finally:
        ledger.close()
    if row is not None:
        # The run's directory holds no patient id (docs/privacy.md): the row as the recordings know it, with
        # the patient's ref; the id stays in the ledger.
        extract = {k: v for k, v in asdict(row).items() if k != "patient_id"}
        (out / "ledger.json").write_text(json.dumps(extract, indent=2) + "\n")
    ok = final.state == TaskStateName.DONE
    print(f"\nrun {final.run_id}: {outcome(final)} in {wall:.1f} s"
          f"{'' if ok else ' - ' + (final.last_error or final.state.value)}")
    print(f"  Rerun recording   {rrd}    (view: rerun {rrd})")
    print(f"  session (MCAP)    {mcap}   (replay: swab replay {mcap})")
    print(f"  ledger row        {out / 'ledger.json'}  (all runs: swab ledger --db {ledger_path})")
    print(f"  delete this run   swab ledger --db {ledger_path} forget {final.run_id} --yes   (docs/privacy.md)")
    print(f"  service logs      {out / 'logs'}/")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
