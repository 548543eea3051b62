"""The lockstep replay's comparison: each key's decisions in order; keys may interleave (concurrent branches)."""

from __future__ import annotations

from services.interfaces.task import TaskEvent, TaskEventKind, TaskStateName
from services.record.lockstep import compare


def _cmd(key: str, trigger: str, request: str = "", reply: str = "") -> TaskEvent:
    return TaskEvent(stamp_ns=1, seq=0, kind=TaskEventKind.COMMAND, trigger=trigger, key=key, request=request,
                     reply=reply)


def _to(state: TaskStateName) -> TaskEvent:
    return TaskEvent(stamp_ns=1, seq=0, kind=TaskEventKind.TRANSITION, dest=state, trigger="t")


FK = _cmd("swab/kinematics/fk", "reply", reply='{"id": "a", "tool_pose": [1.0]}')
PLAN = _cmd("swab/kinematics/plan", "reply", reply='{"id": "b", "duration_s": 1.0}')
TRAJ = _cmd("swab/motors/cmd", "Trajectory", request='{"id": "c", "points": [1.0, 2.0]}')
GOTO = _cmd("swab/base/cmd", "BaseRequest", request='{"id": "d", "cmd": "goto"}')
MOVE = _cmd("swab/base/cmd", "BaseRequest", request='{"id": "e", "cmd": "move"}')


def test_branches_may_interleave_across_keys() -> None:
    recorded = [_to(TaskStateName.PICK_SWAB), GOTO, FK, PLAN, TRAJ, _to(TaskStateName.SAMPLE)]
    replayed = [_to(TaskStateName.PICK_SWAB), PLAN, TRAJ, GOTO, FK, _to(TaskStateName.SAMPLE)]
    assert compare(recorded, replayed) == []


def test_one_keys_order_is_a_decision() -> None:
    recorded = [_to(TaskStateName.PICK_SWAB), GOTO, MOVE]
    replayed = [_to(TaskStateName.PICK_SWAB), MOVE, GOTO]
    assert compare(recorded, replayed)


def test_a_command_is_not_moved_across_a_transition() -> None:
    recorded = [_to(TaskStateName.PICK_SWAB), GOTO, _to(TaskStateName.SAMPLE), FK]
    replayed = [_to(TaskStateName.PICK_SWAB), GOTO, FK, _to(TaskStateName.SAMPLE)]
    assert compare(recorded, replayed)


def test_payloads_still_count() -> None:
    other = _cmd("swab/motors/cmd", "Trajectory", request='{"id": "c", "points": [1.0, 2.5]}')
    problems = compare([TRAJ], [other])
    assert problems and "points[1]" in problems[0]


def test_an_optional_field_added_since_the_recording_is_the_same_only_while_null() -> None:
    old = _cmd("swab/base/cmd", "BaseRequest", request='{"id": "d", "cmd": "goto"}')
    null = _cmd("swab/base/cmd", "BaseRequest", request='{"id": "d", "cmd": "goto", "travel_mm": null}')
    set_ = _cmd("swab/base/cmd", "BaseRequest", request='{"id": "d", "cmd": "goto", "travel_mm": 30.0}')
    assert compare([old], [null]) == [] and compare([null], [old]) == []
    assert compare([old], [set_]) and compare([set_], [old])
