"""Chaos bench: what the bench's own bus session sees (actuator states, task, tokens) and the stop analysis.

Every payload is decoded into a plain dict, not into the services' message types, so the bench keeps
working while those types gain fields; only the few fields it reads must exist.
"""

from __future__ import annotations

import contextlib
import json
import re
import threading
import time
import uuid
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from services.common.bus import zenoh_config
from services.common.keys import Keys
from services.common.launch import ROOT

CLIENT = "bench"


def _moving_motors(d: dict[str, Any]) -> bool:
    return d.get("status") in ("moving", "homing") or any(abs(m.get("velocity_mm_s", 0.0)) > 1e-9
                                                          for m in d.get("motors", []))


def _moving_base(d: dict[str, Any]) -> bool:
    return bool(d.get("moving")) or any(abs(v) > 1e-9 for v in d.get("velocity_mm_s", []) or [])


class Observer:
    """The bench's session on the router: every actuator state and task message, with local receive times."""

    def __init__(self, endpoint: str, prefix: str) -> None:
        self.keys = Keys(prefix)
        self.session = zenoh.open(zenoh_config(ROOT / "configs/zenoh/client.json5", connect=[endpoint]))
        self.cv = threading.Condition()
        # (stamp_ns, rx_ns, moving or the dict) per stream
        self.motors: list[tuple[int, int, bool]] = []
        self.base: list[tuple[int, int, bool]] = []  # base/state (the platform service)
        self.world_base: list[tuple[int, int, bool]] = []  # sim/world's stage truth (the sim's own stage)
        self.suction: list[tuple[int, int, dict[str, Any]]] = []
        self.task: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.alive: set[str] = set()
        self.last_motors: dict[str, Any] = {}
        self.last_base: dict[str, Any] = {}
        self._state_since = 0  # local receive time of the first task state with the current `state`
        k = self.keys
        self._subs = [
            self.session.declare_subscriber(k.motors_state, self._on(self._motors)),
            self.session.declare_subscriber(k.sim_world, self._on(self._world)),
            self.session.declare_subscriber(k.tool_suction_state, self._on(self._suction)),
            self.session.declare_subscriber(k.task_state, self._on(self._task)),
            self.session.declare_subscriber(k.task_events, self._on(self._event)),
            self.session.liveliness().declare_subscriber(k.alive("*"), self._on_token, history=True),
        ]
        self.estops: list[int] = []  # local receive times of every e-stop sample
        self._subs.append(self.session.declare_subscriber(
            k.safety_estop, lambda _s: self.estops.append(time.time_ns())))
        if hasattr(k, "base_state"):  # the platform service's stream (older stacks: only the sim's truth)
            self._subs.append(self.session.declare_subscriber(k.base_state, self._on(self._base)))
        self._token = self.session.liveliness().declare_token(k.alive(CLIENT))

    # --- intake (Zenoh threads: decode, append, notify) --------------------------------------------
    def _on(self, handle: Callable[[dict[str, Any], int, int], None]) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            rx = time.time_ns()
            try:
                d = msgspec.json.decode(sample.payload.to_bytes())
            except msgspec.DecodeError:
                return
            if not isinstance(d, dict):
                return
            with self.cv:
                handle(d, int(d.get("stamp_ns", rx)), rx)
                self.cv.notify_all()
        return cb

    def _motors(self, d: dict[str, Any], stamp: int, rx: int) -> None:
        self.motors.append((stamp, rx, _moving_motors(d)))
        self.last_motors = d

    def _base(self, d: dict[str, Any], stamp: int, rx: int) -> None:
        self.base.append((stamp, rx, _moving_base(d)))
        self.last_base = d

    def _world(self, d: dict[str, Any], stamp: int, rx: int) -> None:
        self.world_base.append((stamp, rx, bool(d.get("base", {}).get("moving"))))

    def _task(self, d: dict[str, Any], _stamp: int, rx: int) -> None:
        d["_rx"] = rx  # local receive time: the runner stamps with its message clock, not the wall
        if not self.task or self.task[-1].get("state") != d.get("state"):
            self._state_since = rx
        self.task.append(d)

    def _event(self, d: dict[str, Any], _stamp: int, rx: int) -> None:
        d["_rx"] = rx  # local receive time
        self.events.append(d)

    def _suction(self, d: dict[str, Any], stamp: int, rx: int) -> None:
        self.suction.append((stamp, rx, d))

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            self.cv.notify_all()

    # --- waiting ------------------------------------------------------------------------------------
    def wait(self, pred: Callable[[], Any], timeout_s: float) -> Any:
        with self.cv:
            return self.cv.wait_for(pred, timeout_s)

    def transitions(self, since: int = 0) -> list[str]:
        with self.cv:
            return [e["dest"] for e in self.events[since:] if e.get("kind") == "transition" and e.get("dest")]

    def quiet_end(self, mark: int, quiet_s: float, timeout_s: float, not_before_ns: int = 0) -> str | None:
        """Wait until the runner is in an end state and has made no transition for `quiet_s`, counted from
        `not_before_ns` at the earliest (a fault may still lead to an automatic withdrawal, and a thawed
        runner may still act on what it missed); that state, or None at the timeout.

        Transitions after event `mark` and task states both count: an event published while the router
        was down is lost, the state is published again every half second.
        """
        ends = ("done", "fault", "idle")

        def quiet() -> bool:
            if not self.task or self.task[-1].get("state") not in ends:
                return False
            tr = [e["_rx"] for e in self.events[mark:] if e.get("kind") == "transition"]
            since = max([not_before_ns, self._state_since, *tr[-1:]])
            return time.time_ns() - since >= quiet_s * 1e9

        ok = self.wait(quiet, timeout_s)
        return self.task_now().get("state") if ok else None

    def fresh_ms(self, series: list[tuple[int, int, bool]], since_ns: int, timeout_s: float) -> float | None:
        """ms from `since_ns` to the first state of `series` received after it (None: none within the timeout)."""
        self.wait(lambda: bool(series) and series[-1][1] >= since_ns, timeout_s)
        got = [rx for _s, rx, _m in series if rx >= since_ns]
        return (min(got) - since_ns) / 1e6 if got else None

    def task_now(self) -> dict[str, Any]:
        with self.cv:
            return dict(self.task[-1]) if self.task else {}

    def moving_now(self) -> bool:
        with self.cv:
            last = [s[-1][2] for s in (self.motors, self.base, self.world_base) if s]
            return any(last)

    def marks(self) -> dict[str, int]:
        with self.cv:
            return {"events": len(self.events), "task": len(self.task)}

    # --- commands (plain JSON bodies, error replies as dicts) ---------------------------------------
    def query(self, key: str, body: dict[str, Any], timeout_s: float = 5.0) -> tuple[bool, dict[str, Any]]:
        body = {"id": f"{CLIENT}-{uuid.uuid4().hex[:8]}", "stamp_ns": time.time_ns(), "seq": 0, **body}
        for rep in self.session.get(key, payload=json.dumps(body).encode(), timeout=timeout_s):
            if rep.ok is not None:
                return True, msgspec.json.decode(rep.ok.payload.to_bytes())
            assert rep.err is not None
            try:
                return False, msgspec.json.decode(rep.err.payload.to_bytes())
            except msgspec.DecodeError:
                return False, {"error": {"code": "error", "message": rep.err.payload.to_string()}}
        return False, {"error": {"code": "timeout", "message": f"no reply from {key} within {timeout_s} s"}}

    def close(self) -> None:
        ents: list[Any] = [self._token, *self._subs]
        for s in ents:
            with contextlib.suppress(zenoh.ZError):
                s.undeclare()
        self.session.close()


def stop_time(series: list[tuple[int, int, bool]], t_fault_ns: int, t_end_ns: int) -> dict[str, Any]:
    """How one actuator's states (stamp, rx, moving) behaved from the fault to `t_end_ns`.

    `stop_ms`: from the fault to the stamp of the state at rest that follows its last moving state, i.e.
    at rest for good (0: it never moved after the fault; None: its last state moves, or no state came
    although it was moving: the publisher was down). `moved_again`: a motion started after the fault (it
    was at rest at the fault, or came to rest after it, and then moved). `first_state_ms`: the first state
    after the fault.
    """
    before = [s for s in series if s[0] < t_fault_ns]
    after = [s for s in series if t_fault_ns <= s[0] <= t_end_ns]
    moving = bool(before and before[-1][2])
    last_moving = max((i for i, s in enumerate(after) if s[2]), default=None)
    if last_moving is None:
        stop_ms = None if moving and not after else 0.0
        if moving and after:
            stop_ms = (after[0][0] - t_fault_ns) / 1e6
    elif last_moving + 1 < len(after):
        stop_ms = (after[last_moving + 1][0] - t_fault_ns) / 1e6
    else:
        stop_ms = None
    if moving:
        first_rest = next((i for i, s in enumerate(after) if not s[2]), None)
        again = first_rest is not None and any(s[2] for s in after[first_rest:])
    else:
        again = last_moving is not None
    return {"moving_at_fault": moving, "stop_ms": stop_ms, "moved_again": again, "states_after": len(after),
            "first_state_ms": (after[0][0] - t_fault_ns) / 1e6 if after else None}


LOG_LINE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \w+ [\w.]+: (.*)$")
DONE = re.compile(r"\b(\S+) (\S+) done: (\w+)")


def log_stops(paths: list[Path], t_fault_ns: int, t_end_ns: int) -> list[dict[str, Any]]:
    """`<kind> <id> done: <reason>` lines (motors and platform log every motion's end) after the fault.

    Log stamps are local wall time with milliseconds: the stop as the service itself saw it, for the
    cases the bus cannot show (the router was down).
    """
    out = []
    for p in paths:
        for line in p.read_text(errors="replace").splitlines():
            m = LOG_LINE.match(line)
            if not m:
                continue
            t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
            t_ns = int(t * 1e9)
            d = DONE.search(m.group(2))
            if d and t_fault_ns - 5_000_000 <= t_ns <= t_end_ns:
                out.append({"log": p.name, "ms": (t_ns - t_fault_ns) / 1e6, "motion": d.group(1),
                            "reason": d.group(3)})
    return out
