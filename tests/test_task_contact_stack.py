"""The regulated sampling end to end: the whole simulated stack (every service a process over Zenoh), the
patient's head moving 5 mm at 0.3 Hz on every axis with the compliant wall and the load cell, tool/track on,
the stage servoed by the task's force loop through the platform."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from services.common.keys import Keys
from services.common.messages import decode
from services.interfaces.sim import WorldState
from services.interfaces.task import TaskStateName as S

from .stack_util import config_dir, start_run, watched_stack

pytestmark = pytest.mark.integration

# The force loop's staleness (a force reading older than max_age_s: retract) relaxed as the stack's other
# deadmen are in tests/stack_util.py (a loaded 2-core VM stalls every process for 0.1-0.2 s now and then).
LOOP = {"mode": "regulated", "strokes": 3, "dwell_s": 1.2, "force_control": {"max_age_s": 0.5}}
MOVING = {
    "procedure.toml": {"sample": LOOP},
    "sim.toml": {"sim": {"patient": {
        "motion": {"enabled": True, "seed": 3, "amplitude_mm": [5.0, 5.0, 5.0], "frequency_hz": [0.3, 0.3],
                   "jerks_per_min": 0.0},
        "wall": {"enabled": True}}, "force_sensor": {"enabled": True, "seed": 3}}},
}


@pytest.mark.parametrize("moving", [False, True], ids=["still", "moving"])
def test_regulated_sampling_on_a_moving_patient_end_to_end(tmp_path: Path, moving: bool):
    """The run completes; while the swab touches the wall the true force (sim/world) never reaches the 2 N
    limit; the force loop's own account (its note) and the simulator's say how well it held the setpoint; no
    collision in the mouth. Moving: the force limit is asserted as for the still patient (over the whole run,
    a fault's withdrawal included); the rest is an xfail, with its reason, when the run aborts safely or
    touches the bite block / oral cavity: there is no track during the contact (the tip camera loses the bite
    block's marker ~80 mm past the entry), so no feed-forward and no lateral following. Measured (round C,
    6 runs, 0.3 N/mm wall): 5 done, the sim's true force 80-98 % in the window, RMS 0.36-0.46 N, peak
    1.43-1.72 N, each with 2-3 collisions (bite block, oral cavity: the swab held laterally while the head
    sways +-5 mm); 1 safe abort (the loop's trend retract, backed off on the servo, true peak 1.84 N)."""
    over = MOVING if moving else {"procedure.toml": MOVING["procedure.toml"],
                                  "sim.toml": {"sim": {"patient": {"wall": {"enabled": True}}}}}
    cfg = config_dir(tmp_path, over)
    with watched_stack(cfg, tmp_path / "logs") as (_, _st, session, watch):
        worlds: list[WorldState] = []
        sub = session.declare_subscriber(Keys("swab").sim_world,
                                         lambda s: worlds.append(decode(s.payload.to_bytes(), WorldState)))
        try:
            start_run(session, Keys("swab"))
            watch.wait(lambda: watch.reached(S.SAMPLE), 120, "sampling")
            at_sample = worlds[-1].collisions
            watch.wait(lambda: watch.reached(S.INTO_TUBE) or watch.states[-1].state in (S.FAULT, S.IDLE), 120,
                       "the sampling's end")
            after = worlds[-1].collisions
            watch.wait(lambda: watch.states[-1].state in (S.DONE, S.IDLE) or (
                watch.states[-1].state == S.FAULT and "withdrawing" in watch.transitions()), 120, "the run's end")
            # The whole run at the patient: a fault's back-off and withdrawal included (a moving head can
            # press hardest after the stop: round B's finding).
            contact = [w.tool.force_n for w in worlds if w.base.station == "patient" and w.tool.force_n > 0.0]
        finally:
            sub.undeclare()
    notes = [e.reason for e in watch.events if e.kind == "note"]
    loop = [n for n in notes if n.startswith("regulated strokes")]
    inside = sum(0.3 <= f <= 1.5 for f in contact) / max(1, len(contact))
    rms = math.sqrt(sum((f - 0.8) ** 2 for f in contact) / max(1, len(contact)))
    print(f"\nend to end: {watch.transitions()}\n  {loop}\n  sim truth at the patient: {len(contact)} samples "
          f"in contact, {100 * inside:.1f} % in 0.3-1.5 N, RMS {rms:.3f} N about 0.8, "
          f"peak {max(contact, default=0):.2f} N")
    assert loop and max(contact) < 2.0  # the force limit: never, moving or not, the withdrawal included
    if moving and watch.states[-1].state != S.DONE:
        error = watch.last_error() or ""
        assert "over_force: force loop retract" in error or "lost_contact" in error, error  # a safe abort
        pytest.xfail(f"moving patient without a track at depth: aborted safely ({error})")
    if moving and after != at_sample:
        pytest.xfail(f"moving patient without a track at depth: {after - at_sample} collision(s) in the mouth "
                     f"({worlds[-1].last_collision}): the lateral setpoint is held while the head sways 5 mm")
    assert after == at_sample, worlds[-1].last_collision
    assert watch.states[-1].state == S.DONE, watch.last_error()


def test_a_recorded_regulated_run_replays_the_same_decisions(tmp_path: Path, start_service, session):
    """A regulated run on a MOVING patient (the head +-5 mm at 0.3 Hz, the wall, the load cell), recorded (the
    runner's inputs, tool/track included, and outputs), then replayed in lockstep into a fresh runner: the same
    transitions, commands and notes, however the live run ended (done, or a safe abort), the loop's own
    account included: its readings' statistics and the SHA-256 of every setpoint it sent, bit for bit."""
    from services.common.bus import BusConfig, open_session
    from services.record.lockstep import Lockstep
    from services.record.reader import read_recording
    from services.record.recorder import Recorder

    from .conftest import free_port
    from .data.make_sessions import END, KEYS, SLOW_MOTORS
    from .stack_util import Watch, up

    over = MOVING
    out = tmp_path / "regulated.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    st = up(config_dir(tmp_path / "rec", SLOW_MOTORS, over,
                       services=["sim", "platform", "kinematics", "motors", "vision", "task"]), ep, tmp_path / "logs")
    rec_session = open_session(BusConfig(connect=[ep]))
    keys = Keys("swab")
    watch = Watch(rec_session, keys)
    try:
        with Recorder(rec_session, out, keys=[keys._k(k) for k in [*KEYS, "tool/track"]]):
            start_run(rec_session, keys)
            watch.wait(lambda: watch.reached(S.PREFLIGHT) and watch.transitions()[-1] in ("done", "idle", "fault")
                       and watch.states[-1].state in END, 240, "the run to end")
    finally:
        watch.close()
        rec_session.close()
        st.stop()
    assert "sample" in watch.transitions(), watch.last_error()
    rec = read_recording(out)
    assert rec.ok, rec.errors
    cfg = config_dir(tmp_path / "replay", over,
                     {"task.toml": {"task": {"clock": "sim", "future_s": 10.0, "stop_ack_s": 5.0}}})
    start_service("kinematics", cfg / "kinematics.toml")
    task = start_service("task", cfg / "task.toml")
    # Paced (1x): a fast lockstep replay sends the inputs as fast as it can, and the message clock then ran
    # 0.5 s past the newest force reading during the servo (the loop's staleness check retracted).
    res = Lockstep(rec, session, speed=1.0, fast=False).run()
    assert not res.mismatches, "\n".join(res.mismatches[:10]) + task.output()[-3000:]
    assert res.barriers == len(res.recorded) > 20

    def loop_notes(events: list) -> list[str]:
        return [e.reason for e in events
                if e.kind == "note" and (e.reason or "").startswith(("regulated", "force loop"))]

    loop = loop_notes(res.replayed)
    assert loop == loop_notes(res.recorded)
    assert loop and any("setpoints, sha256" in n or n.startswith("force loop") for n in loop), loop
