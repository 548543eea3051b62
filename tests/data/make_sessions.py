"""Regenerate the recorded sessions in tests/data/ (`.venv/bin/python -m tests.data.make_sessions`).

Each runs the whole simulated stack with the tests' fast procedure, records the runner's inputs and outputs
(no camera frames and no simulator truth, to keep the files small) and stops when the run ends:
- nominal.mcap: the full procedure, done;
- seal_retry.mcap: the first grasp does not seal, the second does; aborted by the operator in front of the
  patient (the rest repeats the nominal run);
- over_force.mcap: the patient sits closer than assumed, on a very stiff wall the guarded insertion cannot
  stop at in time: over-force in the throat, fault, the automatic withdrawal out of the mouth, fault.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from services.common.bus import BusConfig, open_session
from services.common.keys import Keys
from services.interfaces.task import Abort, TaskStateName
from services.record.recorder import Recorder

from ..conftest import free_port
from ..stack_util import Watch, config_dir, start_run, up

HERE = Path(__file__).resolve().parent
# Inputs and outputs of the runner; the kinematics state is recomputed live in a replay, so it is left out.
KEYS = ["motors/**", "tool/detections", "tool/suction/**", "tool/force", "tool/status", "safety/**", "task/**",
        "base/**", "kinematics/plan", "kinematics/fk"]
SLOW_MOTORS = {"motors.toml": {"motors": {"rate_hz": 50.0}}}
SCENARIOS = {
    "nominal": {},
    "seal_retry": {"sim.toml": {"sim": {"seal_failures": 1}}},
    "over_force": {"station.toml": {"patient": {"stiffness_n_per_mm": 10.0}},
                   "procedure.toml": {"sample": {"nominal_depth_mm": 115.0}}},
}
END = {TaskStateName.DONE, TaskStateName.FAULT, TaskStateName.IDLE}


def record(name: str, overrides: dict, out: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        ep = f"tcp/127.0.0.1:{free_port()}"
        st = up(config_dir(t, SLOW_MOTORS, overrides,
                           services=["sim", "platform", "kinematics", "motors", "vision", "task"]), ep, t / "logs")
        session = open_session(BusConfig(connect=[ep]))
        keys = Keys("swab")
        watch = Watch(session, keys)
        try:
            with Recorder(session, out, keys=[keys._k(k) for k in KEYS]):
                start_run(session, keys)
                if name == "seal_retry":
                    watch.wait(lambda: watch.reached(TaskStateName.GO_TO_PATIENT), 120, "the pick")
                    from services.common.bus import request
                    from services.interfaces.task import TaskReply

                    request(session, keys.task_cmd, Abort(id="gen-abort", stamp_ns=time.time_ns(), seq=0,
                                                          reason="end of the recorded scenario"), TaskReply)
                watch.wait(lambda: watch.states and watch.states[-1].state in END
                           and watch.reached(TaskStateName.PREFLIGHT), 240, "the run to end")
                if name == "over_force":
                    watch.wait(lambda: watch.transitions()[-2:] == ["withdrawing", "fault"]
                               and watch.states[-1].state in END, 120, "the withdrawal")
                # The final task state and events reach the recorder before it closes.
                n = len(watch.events)
                watch.wait(lambda: len(watch.events) >= n, 1, "events")
        finally:
            watch.close()
            session.close()
            st.stop()
    print(f"{name}: {out} ({out.stat().st_size / 1e6:.2f} MB), transitions {watch.transitions()}")


def main(argv: list[str]) -> int:
    names = argv or list(SCENARIOS)
    for name in names:
        record(name, SCENARIOS[name], HERE / f"{name}.mcap")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
