"""The safety-critical services run at real-time priority, everything else at normal priority."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from services.common import realtime


def _policies(pid: int) -> set[tuple[int, int]]:
    """(policy, real-time priority) of every thread of `pid`."""
    out = set()
    for t in Path(f"/proc/{pid}/task").iterdir():
        tid = int(t.name)
        out.add((os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority))
    return out


def _can_rt() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))
    except OSError:
        return False
    realtime.normal()
    return True


@pytest.mark.skipif(not _can_rt(), reason="no CAP_SYS_NICE here: real-time priority cannot be granted")
def test_actuators_run_real_time_and_the_rest_normal(start_service) -> None:
    motors = start_service("motors")
    kin = start_service("kinematics")
    # Every thread of the motors service, Zenoh's runtime threads included, at its table priority.
    assert _policies(motors.proc.pid) == {(os.SCHED_RR, realtime.PRIORITIES["motors"])}
    # A CPU-heavy service without a deadline never competes with them, even though the test process's
    # own Zenoh threads (its parent's) run at real-time priority.
    assert _policies(kin.proc.pid) == {(os.SCHED_OTHER, 0)}


def test_priority_table_and_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(realtime.ENV, raising=False)
    assert realtime.priority_for("motors") == 20 and realtime.priority_for("kinematics") == 0
    assert realtime.PRIORITIES["router"] > max(v for k, v in realtime.PRIORITIES.items() if k != "router")
    monkeypatch.setenv(realtime.ENV, "7")
    assert realtime.priority_for("kinematics") == 7
    monkeypatch.setenv(realtime.ENV, "500")
    assert realtime.priority_for("motors") == 99
