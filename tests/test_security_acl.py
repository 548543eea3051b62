"""Deny by default with the generated policy, over the whole secure stack: what is needed runs, nothing else does.

One stack per module (a router process with mutual TLS and the access control of services/common/acl.py, every
service with its certificate). Clients with valid certificates under the wrong roles try every command and
forged sample; nothing moves, the runner decides as in a clean run, and the router's audit names each attempt.
"""

from __future__ import annotations

import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.common.bus import request
from services.common.keys import Keys
from services.common.messages import decode, encode
from services.interfaces.kinematics import FkReply, FkRequest, Setpoint
from services.interfaces.motors import Enable, MotorStatus, Trajectory
from services.interfaces.platform import BaseCmd, BaseRequest, BaseStatus
from services.interfaces.safety import ClearLatch, EStop, Heartbeat
from services.interfaces.task import Abort, Rearm, Start, TaskReply
from services.interfaces.task import TaskStateName as S
from services.interfaces.toolhead import Detections, ForceReading, SuctionCmd, SuctionCommand

from .secure_util import FORGED_SEQ, Observer, SecureStack, operator_clear, wait_for
from .stack_util import Watch, start_run

pytestmark = pytest.mark.integration

KEYS = Keys("swab")
NOMINAL = ["preflight", "pick_swab", "go_to_patient", "sample", "retract", "into_tube", "break_off", "release",
           "home", "done"]
SERVICES = ["kinematics", "sim", "platform", "motors", "vision", "task", "monitor"]
# Every identity but the router's (trusted with everything: a router-to-router link, never a client's).
CLIENTS = ("kinematics", "motors", "vision", "platform", "task", "monitor", "recorder", "sim", "operator")
# Every denial the module's attempts caused so far: the router's audit must log these and nothing else (a
# denial of anything the legitimate stack does would be a missing grant).
EXPECTED: set[tuple[str, str, str, str]] = set()


def others(*allowed: str) -> tuple[str, ...]:
    """The client identities that must not do what only `allowed` may."""
    return tuple(r for r in CLIENTS if r not in allowed)


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureStack]:
    tmp = tmp_path_factory.mktemp("secure")
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("SWAB_INSECURE", raising=False)
        st = SecureStack(tmp, services=SERVICES, extra={
            "monitor": ["--save", str(tmp / "monitor.rrd"), "--no-serve", "--no-spawn"]})
        try:
            yield st
        finally:
            codes = st.stop()
            assert all(c == 0 for c in codes.values()), codes


@pytest.fixture(scope="module")
def attackers(secure: SecureStack) -> dict[str, zenoh.Session]:
    """One session per client identity, each with a valid certificate of its own role."""
    return {r: secure.client(r) for r in CLIENTS}


@pytest.fixture(scope="module")
def watch(secure: SecureStack) -> Iterator[tuple[Watch, Observer]]:
    # An observer identity (read-only on every sample): the monitor role may no longer subscribe to the task
    # runner's tool/detections (it takes the viewers' copy), and the observer checks forged detections too.
    s = secure.client("operator")
    w, o = Watch(s, KEYS), Observer(s)
    try:
        yield w, o
    finally:
        w.close()
        o.close()


def _ledger(tmp: Path) -> list[tuple]:
    with sqlite3.connect(tmp / "ledger.sqlite") as db:
        return db.execute("SELECT sample_id, tube_id, outcome, failure_reason, step FROM runs ORDER BY start_ns"
                          ).fetchall()


def _forge(sessions: dict[str, zenoh.Session], stop: threading.Event, sent: list[int]) -> None:
    """Forged tip forces (the issue's steady 0.8 N, and an over-force 2.5 N that a runner would fault on) and a
    forged detection from every wrong role, every 20 ms, until `stop`."""
    n = 0
    while not stop.is_set():
        for s in sessions.values():
            now = time.time_ns()
            s.put(KEYS.tool_force, encode(ForceReading(stamp_ns=now, seq=FORGED_SEQ + n,
                                                       force_n=0.8 if n % 4 else 2.5)))
            s.put(KEYS.tool_detections, encode(Detections(stamp_ns=now, seq=FORGED_SEQ + n, frame_stamp_ns=now,
                                                          frame_seq=n, tip_stamp_ns=now, camera="forged",
                                                          detections=[])))
            n += 1
        sent[0] = n
        stop.wait(0.02)


def test_procedure_runs_to_done_and_forged_force_never_reaches_the_runner(secure, attackers, watch):
    """The whole procedure as the operator, under deny-by-default; every wrong role forges force and detections
    from go_to_patient to the end of sampling. The run is the clean run's: done, success in the ledger, the
    swab sampled by true contact (the simulator's truth), no over-force; no consumer ever got a forged sample;
    the only denials at the router are the forgers' (the legitimate stack needed nothing denied)."""
    w, obs = watch
    op = secure.client("operator")
    forgers = {r: attackers[r] for r in others("vision")}
    stop, sent = threading.Event(), [0]
    t = threading.Thread(target=_forge, args=(forgers, stop, sent), daemon=True)
    start_run(op, KEYS)
    try:
        w.wait(lambda: w.reached(S.GO_TO_PATIENT) or w.reached(S.FAULT) or w.reached(S.IDLE), 120, "go_to_patient")
        t.start()
        w.wait(lambda: w.reached(S.RETRACT) or w.reached(S.FAULT) or w.reached(S.IDLE), 120, "sampling to end")
    finally:
        stop.set()
        if t.ident is not None:
            t.join()
    w.wait(lambda: w.transitions()[-1:] in (["done"], ["fault"], ["idle"]), 120, "the run to end")
    assert w.transitions() == NOMINAL, (w.transitions(), w.last_error())
    assert not any("over-force" in (e.reason or "") for e in w.events)
    wait_for(lambda: [r for r in _ledger(secure.tmp) if r[2] != "running"], 10, "the ledger's outcome")
    assert _ledger(secure.tmp) == [("S1", "t1", "success", None, "home")]
    world = obs.fresh(KEYS.sim_world)
    (swab,) = [s for s in world.swabs if s.sampled]
    assert swab.sample_contact_s > 0 and swab.broken and swab.tube == "t1", swab
    assert sent[0] > 100, sent
    assert obs.forged == [], obs.forged[:3]
    expected = {(r, "put", "ingress", k) for r in forgers for k in (KEYS.tool_force, KEYS.tool_detections)}
    secure.wait_denied(expected)
    EXPECTED.update(expected)
    assert secure.denials() == EXPECTED, secure.denials() - EXPECTED
    print(f"\n{sent[0]} forged samples of each kind from {len(forgers)} roles; denials logged: {len(expected)}")


# --- every command and forged sample from every wrong role, against the stack at rest ---------------------------
def _rid(role: str) -> str:
    return f"{role}-{uuid.uuid4().hex[:8]}"


def _head() -> dict[str, Any]:
    return {"stamp_ns": time.time_ns(), "seq": 0}


def _queries(role: str, cable_mm: list[float]) -> list[tuple[str, bytes]]:
    """Every command a wrong role might send, each naming the legitimate client (the worst case: the real
    task's token is alive, so a command that got through would be obeyed)."""
    h = _head()
    target = [c + 5.0 for c in cable_mm]
    task_cmds = [Start(id=_rid(role), **h, sample_id="S9", patient_id="P9"), Rearm(id=_rid(role), **h),
                 Abort(id=_rid(role), **h, reason="forged")]
    return [
        *((KEYS.task_cmd, encode(c)) for c in task_cmds),
        (KEYS.motors_cmd, encode(Enable(id=_rid(role), **h, client="task"))),
        (KEYS.motors_cmd, encode(Trajectory(id=_rid(role), **h, client="task", points=[
            Setpoint(t_s=0.0, cable_mm=cable_mm, alpha_rad=[0.0] * 4),
            Setpoint(t_s=1.0, cable_mm=target, alpha_rad=[0.0] * 4)]))),
        (KEYS.base_cmd, encode(BaseRequest(id=_rid(role), **h, cmd=BaseCmd.MOVE, client="task",
                                           delta_mm=[30.0, 0.0, 0.0]))),
        (KEYS.base_cmd, encode(BaseRequest(id=_rid(role), **h, cmd=BaseCmd.GOTO, client="task", station="patient"))),
        (KEYS.tool_suction_cmd, encode(SuctionCommand(id=_rid(role), **h, cmd=SuctionCmd.OFF, client="task"))),
        (KEYS.tool_suction_cmd, encode(SuctionCommand(id=_rid(role), **h, cmd=SuctionCmd.VENT, client="task"))),
    ]


# Who may send each query, and the samples a wrong role forges (any payload: a forgery need not decode).
QUERY_SERVERS = {KEYS.task_cmd: ("operator",), KEYS.motors_cmd: ("task",), KEYS.base_cmd: ("task",),
                 KEYS.tool_suction_cmd: ("task",)}
FORGED_SAMPLES = {KEYS.safety_heartbeat: ("task",), KEYS.motors_state: ("motors",), KEYS.base_state: ("platform",),
                  KEYS.sim_world: ("sim",), KEYS.tool_suction_state: ("vision",)}


def _at_rest(obs: Observer) -> dict[str, Any]:
    m, b, wd = obs.fresh(KEYS.motors_state), obs.fresh(KEYS.base_state), obs.fresh(KEYS.sim_world)
    return {"motor_steps": [r.position_steps for r in m.motors], "motors": m.status.value,
            "stage_mm": [round(v, 3) for v in b.offset_mm], "stage": b.status.value,
            "true_alpha": [round(a, 6) for a in wd.robot.alpha_true_rad],
            "true_base_mm": [round(v, 3) for v in wd.base.offset_mm]}


def test_wrong_roles_command_nothing_and_forge_nothing(secure, attackers, watch):
    """With a valid certificate under every wrong role: start/rearm/abort, a motor trajectory, a stage move and
    goto, suction off and vent, forged heartbeats, states and truth, an impostor queryable, the real task's
    token, eavesdropping on the runner. Nothing moves, the runner and the ledger do not change, every query
    goes unanswered, and the router's log names each attempt."""
    w, obs = watch
    before, n_events, ledger = _at_rest(obs), len(w.events), _ledger(secure.tmp)
    state = w.states[-1].state
    cable = [r.cable_mm for r in obs.fresh(KEYS.motors_state).motors]
    expected: set[tuple[str, str, str, str]] = set()
    pending: list[tuple[str, str, Any]] = []
    declared: list[Any] = []
    heard: list[tuple[str, str]] = []
    try:
        for role, s in attackers.items():
            for key, payload in _queries(role, cable):
                if role not in QUERY_SERVERS[key]:
                    pending.append((role, key, s.get(key, payload=payload, timeout=1.5,
                                                     target=zenoh.QueryTarget.ALL,
                                                     consolidation=zenoh.ConsolidationMode.NONE)))
                    expected.add((role, "query", "ingress", key))
            for key, allowed in FORGED_SAMPLES.items():
                if role not in allowed:
                    # The runner's heartbeat, well formed (it would keep a silent runner's motion going); the
                    # rest need not decode to be forgeries.
                    s.put(key, encode(Heartbeat(**_head(), client="task")) if key == KEYS.safety_heartbeat else
                          b'{"stamp_ns":1,"seq":%d,"forged":true}' % FORGED_SEQ)
                    expected.add((role, "put", "ingress", key))
            if role != "kinematics":  # an impostor of the kinematics service, answering every FK
                declared.append(s.declare_queryable(KEYS.kinematics_fk, lambda q: q.reply(q.key_expr, b"forged")))
                # The recorder's wiretap is a queryable on everything: it hears the query, its answer is dropped.
                expected.add((role, "reply", "ingress", KEYS.kinematics_fk) if role == "recorder" else
                             (role, "declare queryable", "ingress", KEYS.kinematics_fk))
            if role != "task":  # the commanding client's token: it would keep a dead runner's motion going
                declared.append(s.liveliness().declare_token(KEYS.alive("task")))
                expected.add((role, "liveliness token", "ingress", KEYS.alive("task")))
            # The runner's state carries the patient's pseudonym (the recorder records everything: allowed).
            if role not in ("operator", "monitor", "recorder"):
                declared.append(s.declare_subscriber(KEYS.task_state, lambda smp, r=role: heard.append((r, "x"))))
                expected.add((role, "declare subscriber", "ingress", KEYS.task_state))
        answered = [(role, key, r.ok is not None) for role, key, h in pending for r in h]
        # The operator's FK query is answered by the real kinematics alone (target ALL: every queryable).
        fk = list(secure.client("operator").get(
            KEYS.kinematics_fk, payload=encode(FkRequest(id="fk-1", **_head(), alpha_rad=[0.0] * 4)), timeout=5.0,
            target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE))
        secure.wait_denied(expected)
        n_states = len(w.states)
        w.wait(lambda: len(w.states) > n_states, 10, "a task state after the attempts")
    finally:
        for d in declared:
            d.undeclare()
    assert answered == [], answered
    assert len(fk) == 1 and fk[0].ok is not None, [r.err.payload.to_bytes() if r.err else "ok" for r in fk]
    assert decode(fk[0].ok.payload.to_bytes(), FkReply).id == "fk-1"
    assert heard == [], heard[:3]
    assert _at_rest(obs) == before
    assert len(w.events) == n_events, [e for e in w.events[n_events:]]
    assert w.states[-1].state == state and _ledger(secure.tmp) == ledger
    assert obs.forged == [], obs.forged[:3]
    EXPECTED.update(expected)
    assert secure.denials() == EXPECTED, secure.denials() - EXPECTED
    print(f"\n{len(pending)} commands and {len(expected)} attempts in all from {len(attackers)} roles: "
          "all denied, none answered")


# --- the e-stop from every identity; the clear and the re-arm from the operator's alone ----------------------------
def _latched(obs: Observer) -> tuple[bool, bool, bool]:
    return (obs.fresh(KEYS.motors_state).status == MotorStatus.ESTOP,
            obs.fresh(KEYS.base_state).status == BaseStatus.ESTOP, obs.fresh(KEYS.tool_suction_state).estop)


def _wait_latched(obs: Observer, want: bool, timeout_s: float = 10.0) -> int:
    """Until the motors, the stage and the suction all report the latch `want`; the e-stop's arrival (ns)."""
    with obs.cv:
        def all_are() -> bool:
            m, b, u = (obs.last.get(k) for k in (KEYS.motors_state, KEYS.base_state, KEYS.tool_suction_state))
            return None not in (m, b, u) and ((m.status == MotorStatus.ESTOP) == want
                                             and (b.status == BaseStatus.ESTOP) == want and u.estop == want)
        assert obs.cv.wait_for(all_are, timeout_s), f"not every actuator {'latched' if want else 'unlatched'}"
        return max(obs.last[KEYS.motors_state].estop_ns or 0, obs.last[KEYS.base_state].estop_ns or 0)


def test_estop_from_every_identity_and_only_the_operator_clears(secure, attackers, watch):
    """Every identity's e-stop latches the motors, the stage and the suction (the first one mid-run: the runner
    faults); a clear or a re-arm from any other role is denied and clears nothing; the operator's clear is
    answered by all three devices, cleared, and its re-arm takes the runner back to idle."""
    w, obs = watch
    op = secure.client("operator")
    sessions = {**attackers, "router": secure.client("router")}
    expected: set[tuple[str, str, str, str]] = set()
    n, n_events = len(w.transitions()), len(w.events)
    start_run(op, KEYS, "S2")
    w.wait(lambda: any(e.kind == "command" and e.trigger == "Trajectory" for e in w.events[n_events:])
           or w.transitions()[-1] == "fault", 60, "a motion in pick_swab")
    for i, (role, s) in enumerate(sessions.items()):
        s.put(KEYS.safety_estop, encode(EStop(stamp_ns=time.time_ns(), seq=i, source=role, reason="test")))
        rx_ns = _wait_latched(obs, True)
        if i == 0:  # mid-run: the runner faults; every wrong role tries the clear (as "operator") and the re-arm
            w.wait(lambda: w.transitions()[-1] == "fault" and w.states[-1].state == S.FAULT, 30, "the fault")
            pending = []
            for r, a in attackers.items():
                if r == "operator":
                    continue
                h = _head()
                forged = ClearLatch(id=_rid(r), **h, client="operator", reason="forged")
                pending += [a.get(KEYS.safety_clear, payload=encode(forged), timeout=1.5,
                                  target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE),
                            a.get(KEYS.task_cmd, payload=encode(Rearm(id=_rid(r), **h)), timeout=1.5)]
                expected |= {(r, "query", "ingress", KEYS.safety_clear), (r, "query", "ingress", KEYS.task_cmd)}
            answered = [rep for h in pending for rep in h]
            secure.wait_denied(expected)
            assert answered == [] and _latched(obs) == (True, True, True)
            assert w.states[-1].state == S.FAULT and w.transitions()[-1] == "fault"
        operator_clear(op, KEYS, rx_ns, f"after {role}'s e-stop")
        _wait_latched(obs, False)
    assert w.transitions()[n:] == ["preflight", "pick_swab", "fault"], w.transitions()[n:]
    rep = request(op, KEYS.task_cmd, Rearm(id=_rid("op"), **_head()), TaskReply)
    assert rep.accepted, rep.reason
    w.wait(lambda: w.states[-1].state == S.IDLE, 10, "the runner re-armed")
    EXPECTED.update(expected)
    assert secure.denials() == EXPECTED, secure.denials() - EXPECTED
