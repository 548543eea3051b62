"""The whole procedure in simulation, every service in its own process over Zenoh, and its fault paths."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from services.common.bus import BusConfig, open_session
from services.common.keys import Keys
from services.task.messages import TaskStateName as S

from .conftest import free_port
from .stack_util import Watch, config_dir, start_run, up

pytestmark = pytest.mark.integration

NOMINAL = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release",
           "home", "done"]


def _ledger(tmp: Path) -> list[tuple]:
    with sqlite3.connect(tmp / "ledger.sqlite") as db:
        return db.execute("SELECT sample_id, tube_id, outcome, failure_reason, step FROM runs").fetchall()


@pytest.fixture
def stack(tmp_path: Path, request: pytest.FixtureRequest):
    overrides = getattr(request, "param", {})
    ep = f"tcp/127.0.0.1:{free_port()}"
    st = up(config_dir(tmp_path, overrides, services=["sim", "kinematics", "motors", "vision", "task"]), ep,
            tmp_path / "logs")
    session = open_session(BusConfig(connect=[ep]))
    watch = Watch(session, Keys("swab"))
    try:
        yield st, session, watch
    finally:
        watch.close()
        session.close()
        codes = st.stop()
        assert all(c == 0 for c in codes.values()), codes


def test_nominal_procedure_end_to_end(stack, tmp_path: Path):
    st, session, watch = stack
    keys = Keys("swab")
    start_run(session, keys)
    watch.wait(lambda: watch.reached(S.DONE) or watch.reached(S.FAULT) or watch.reached(S.IDLE), 240, "the run to end")
    assert watch.transitions() == NOMINAL, (watch.transitions(), watch.last_error())
    assert any("break detected" in e.reason for e in watch.events if e.kind == "note")
    assert _ledger(tmp_path) == [("S1", "t1", "success", None, "home")]
