"""Recorded sessions replayed into a fresh task runner and kinematics service reproduce the same decisions."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.record.lockstep import Lockstep
from services.record.reader import read_recording

from .data.make_sessions import SCENARIOS
from .stack_util import config_dir

pytestmark = pytest.mark.integration

DATA = Path(__file__).resolve().parent / "data"
# Lossless replay at 2x (the recorded pace doubled: the timing path that 1x takes, in half the suite time), 10x
# (the stress), and lockstep (True: barrier by barrier).
CASES = [("nominal", 2.0, False), ("nominal", 10.0, False), ("nominal", 1.0, True),
         ("seal_retry", 10.0, False), ("seal_retry", 1.0, True), ("over_force", 10.0, False),
         ("over_force", 1.0, True)]


@pytest.mark.parametrize(("name", "speed", "fast"), CASES)
def test_replay_reproduces_transitions_and_commands(name: str, speed: float, fast: bool, tmp_path: Path,
                                                    start_service, session) -> None:
    rec = read_recording(DATA / f"{name}.mcap")
    assert rec.ok, rec.errors
    # The recorded stamps are the recording's: the runner's stamp window follows them, not this host's clock.
    # At full speed one key's samples overtake another's by up to a second (seen: a motors event 0.78 s ahead
    # of the newest motor state), so the window's future bound is wider than live. The stops' replies come from
    # the recording at the barriers' pace, not from a device within 0.25 s: their deadline is the replay's.
    cfg = config_dir(tmp_path, SCENARIOS[name],
                     {"task.toml": {"task": {"clock": "sim", "future_s": 10.0, "stop_ack_s": 5.0}}})
    # The producers (motors, vision, sim) are absent: their inputs come from the recording.
    start_service("kinematics", cfg / "kinematics.toml")
    start_service("task", cfg / "task.toml")
    res = Lockstep(rec, session, speed=speed, fast=fast).run()
    assert res.barriers == len(res.recorded) > 20, res.mismatches[:5]
    assert not res.mismatches, "\n".join(res.mismatches[:10])
    transitions = [e.dest for e in res.replayed if e.kind == "transition"]
    assert transitions == [e.dest for e in res.recorded if e.kind == "transition"]
    commands = [e for e in res.replayed if e.kind == "command" and e.request and e.key.endswith("motors/cmd")]
    assert commands, "no motor command replayed"
