"""The whole simulated stack for integration tests: a copy of configs/ with overrides, run by `Stack`."""

from __future__ import annotations

import contextlib
import copy
import queue
import shutil
import threading
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import tomli_w
import zenoh

from services.common.bus import request
from services.common.keys import Keys
from services.common.messages import decode
from services.interfaces.task import Start, TaskEvent, TaskReply, TaskState, TaskStateName
from services.stack.config import load_stack
from services.stack.launcher import Stack

from .conftest import ROOT

# A faster procedure for tests: same steps, higher speeds, one stroke, coarser bending.
FAST: dict[str, dict[str, Any]] = {
    "procedure.toml": {
        "motion": {"speed_mm_s": 60.0, "accel_mm_s2": 200.0, "slow_speed_mm_s": 20.0, "joint_speed_rad_s": 1.2,
                   "joint_accel_rad_s2": 5.0, "base_speed_mm_s": 60.0},
        "sample": {"strokes": 1, "dwell_s": 1.0},
        "break_off": {"step_deg": 5.0},
    },
    # Safety timing is production's (configs/) except the two margins a stall of the whole machine still
    # breaks. With the real-time table (services/common/realtime.py) the paths hold in isolation under the hog
    # (bench/jitter.py --table: heartbeat gaps max 41 ms, a 100 Hz loop's stop ack max 11 ms, 50 Hz lateness
    # max 21 ms), and the stop acks (0.25 s; seen 6-28 ms) and the tool head's deadman hold here. But with the
    # CPU hog on this 2-core VM shared with other sessions' suites (load 5-7), every path stalled at once for
    # 0.1-0.22 s, mostly every other minute at hh:mm:03 (a probe at SCHED_RR 40 was not run for 90 ms then:
    # the whole VM stalls, above any priority): the platform saw "no heartbeat for 0.221 s" (deadman 0.1 s)
    # and the simulated stage "no request from the host for 0.105-0.160 s" (link timeout 0.1 s). So: deadmen
    # of the moving actuators 0.5 s (the stage's servo setpoint deadman too), the stage link 0.5 s with 0.25 s
    # exchanges (2x the worst stall). Each service's own tests check these at production timing
    # (tests/test_motors*.py, tests/test_platform*.py).
    "motors.toml": {"motors": {"deadman_s": 0.5}},
    "platform.toml": {"platform": {"deadman_s": 0.5, "servo_timeout_s": 0.5}, "backend": {"reply_timeout_s": 0.25}},
    # The tool head runs at normal priority; its frames are not under test here.
    "vision.toml": {"vision": {"camera_rate_hz": 15.0}},
    "sim.toml": {"sim": {"stage": {"transfer_speed_mm_s": 400.0, "link_timeout_s": 0.5}}},
}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> None:
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)  # never share a nested table with FAST or an override


def config_dir(tmp: Path, *overrides: dict[str, dict[str, Any]], services: list[str] | None = None) -> Path:
    """configs/ copied to `tmp`, with each override (file -> nested table) merged in, ledger and pseudonym key
    in `tmp`."""
    d = tmp / "configs"
    shutil.copytree(ROOT / "configs", d)
    # Files that name other files get absolute paths into the copy, so the copy's edits are the ones read.
    ov: dict[str, dict[str, Any]] = {
        "task.toml": {"task": {"ledger": str(tmp / "ledger.sqlite"), "procedure": str(d / "procedure.toml"),
                               "pseudonym_key": str(tmp / "secrets/pseudonym.key")}},
        "sim.toml": {"sim": {"station": str(d / "station.toml"), "robot": str(d / "robot.toml")}},
    }
    for o in (FAST, *overrides):
        for f, t in o.items():
            _merge(ov.setdefault(f, {}), t)
    for f, t in ov.items():
        data = tomllib.loads((d / f).read_text())
        _merge(data, t)
        (d / f).write_text(tomli_w.dumps(data))
    if services is not None:
        st = tomllib.loads((d / "stack.toml").read_text())
        st["stack"]["services"] = [s for s in st["stack"]["services"] if s["name"] in services]
        (d / "stack.toml").write_text(tomli_w.dumps(st))
    return d


class Watch:
    """Task states and events as they arrive, with waits on conditions (no sleeps)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.states: list[TaskState] = []
        self.events: list[TaskEvent] = []
        self._cv = threading.Condition()
        self._subs = [
            session.declare_subscriber(keys.task_state, lambda s: self._add(self.states, s, TaskState)),
            session.declare_subscriber(keys.task_events, lambda s: self._add(self.events, s, TaskEvent)),
        ]

    def _add(self, into: list[Any], s: zenoh.Sample, typ: type) -> None:
        with self._cv:
            into.append(decode(s.payload.to_bytes(), typ))
            self._cv.notify_all()

    def wait(self, pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
        with self._cv:
            ok = self._cv.wait_for(pred, timeout_s)
        assert ok, f"timed out after {timeout_s} s waiting for {what}; last states: " \
                   f"{[s.state.value for s in self.states[-5:]]}; last error: {self.last_error()}"
        return ok

    def reached(self, state: TaskStateName) -> bool:
        return any(e.kind == "transition" and e.dest == state for e in self.events)

    def transitions(self) -> list[str]:
        return [e.dest.value for e in self.events if e.kind == "transition" and e.dest is not None]

    def last_error(self) -> str | None:
        return self.states[-1].last_error if self.states else None

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def start_run(session: zenoh.Session, keys: Keys, sample: str = "S1") -> TaskReply:
    rep = request(session, keys.task_cmd, Start(id=f"t-{uuid.uuid4().hex[:8]}", stamp_ns=time.time_ns(), seq=0,
                                               sample_id=sample, patient_id="P1"), TaskReply)
    assert rep.accepted, rep.reason
    return rep


def up(cfg_dir: Path, endpoint: str, log_dir: Path, extra: dict[str, list[str]] | None = None) -> Stack:
    st = Stack(load_stack(cfg_dir), cfg_dir, "sim", log_dir, endpoint, extra)
    st.start()
    return st


@contextlib.contextmanager
def watched_stack(cfg_dir: Path, log_dir: Path, extra: dict[str, list[str]] | None = None
                  ) -> Iterator[tuple[str, Stack, zenoh.Session, Watch]]:
    """The stack up on a free port, a session and a Watch on it; on exit every service must stop cleanly."""
    from services.common.bus import BusConfig, open_session

    from .conftest import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    st = up(cfg_dir, ep, log_dir, extra)
    session = open_session(BusConfig(connect=[ep]))
    watch = Watch(session, Keys("swab"))
    try:
        yield ep, st, session, watch
    finally:
        watch.close()
        session.close()
        codes = st.stop()
        assert all(c == 0 for c in codes.values()), (codes, {n: p.output()[-2000:] for n, p in st.procs.items()
                                                           if codes.get(n) != 0})


__all__ = ["Watch", "config_dir", "queue", "start_run", "up", "watched_stack"]
