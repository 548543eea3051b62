"""The `swab` command: run a service, or talk to the running stack."""

from __future__ import annotations

import importlib
import sys

# Each service: (config module, default config). `swab <name>` runs it like `python -m services.<name>`.
SERVICE_CONFIGS = {
    "kinematics": "configs/kinematics.toml",
    "motors": "configs/motors.toml",
    "vision": "configs/vision.toml",
    "task": "configs/task.toml",
    "sim": "configs/sim.toml",
    "platform": "configs/platform.toml",
}

USAGE = """usage: swab <command> [args]

services (run one in the foreground):
  kinematics   FK / IK / plan queryables and the estimated robot state
  motors       the eight cable steppers: profiles, limits, homing, e-stop, watchdog
  vision       the tool head: camera + fiducials, suction cup, tip force
  task         the sampling procedure's state machine and ledger
  platform     the base stage: goto/move/stop, e-stop, deadman; `sim` or `serial` backend
  sim          the simulated station and world (simulation only)
  monitor      logs everything to Rerun

operate the procedure:
  run PROC --sample ID --patient ID   start it and follow it to the end
  pause | resume | abort | confirm | retreat | rearm | swab-out | refill | status | estop
  ledger       list the sample ledger

recordings:
  record -o FILE.mcap [KEYS...]      record every sample, token and command to MCAP
  replay FILE.mcap [--speed X | --fast] [--only KEYS] [--exclude KEYS] [--to-rerun OUT.rrd]

tools:
  up           start the router and every service (`swab up --backend sim|real --config DIR`)
  demo         the simulated stack runs the whole procedure, recorded to runs/<id>/ (what `make demo` runs)
  kinematics-demo   the kinematics service alone, queried over Zenoh, with workspace plots
  workspace    sample the workspace and write PNG plots
  certs        the deployment's TLS certificates: `swab certs init|check|issue|show`

`swab <command> --help` for a command's options.
"""


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        sys.stdout.write(USAGE)
        return 0 if args else 2
    cmd, rest = args[0], args[1:]
    if cmd in SERVICE_CONFIGS:
        from services.common.config import run_service_cli

        cfg_mod = importlib.import_module(f"services.{cmd}.config")
        svc_mod = importlib.import_module(f"services.{cmd}.service")
        return run_service_cli(cmd, SERVICE_CONFIGS[cmd], cfg_mod.load_config, svc_mod.main, rest)
    if cmd in ("run", "pause", "resume", "abort", "confirm", "retreat", "rearm", "swab-out", "refill", "status",
               "estop", "ledger"):
        from services.task.cli import main as task_main

        return task_main(args)
    if cmd == "monitor":
        from services.monitor.cli import cli as monitor_cli

        return int(monitor_cli(rest) or 0)
    if cmd in ("record", "replay"):
        from services.record.cli import main as record_main

        return record_main(args)
    if cmd == "up":
        from services.stack.up import cli as up_cli

        return up_cli(rest)
    if cmd == "demo":
        from services.demo import main as demo_main

        return demo_main(rest)
    if cmd == "kinematics-demo":
        from services.kinematics.demo import main as kdemo_main

        return kdemo_main(rest)
    if cmd == "certs":
        from services.common.pki_cli import main as certs_main

        return certs_main(rest)
    if cmd == "workspace":
        from services.robot_model.workspace import main as ws_main

        return int(ws_main(rest) or 0)
    sys.stderr.write(f"swab: unknown command {cmd!r}\n\n{USAGE}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
