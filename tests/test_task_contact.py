"""The regulated sampling (services/task/contact.py) on the fake station with a stage that servos, a head that
moves and a compliant wall: it follows the mouth and holds the force, and each decision path ends as the
safety rules say (over-force -> withdrawn and held for a re-arm; lost contact -> one re-seek, then abort; no
track -> hold, then abort; a servo ended by the stage -> the step fails); the same inputs give the same
setpoints, whichever order the tracks arrive in within their margin."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from services.interfaces import toolhead as vm
from services.interfaces.platform import BaseCmd, BaseEvent, BaseEventKind, BaseServo, BaseStatus, DoneReason
from services.interfaces.task import TaskStateName as S
from services.task.config import TaskParams, load_procedure

from .conftest import ROOT
from .task_fakes import sample
from .task_station import OBJECTS, FakeStation, R, make, notes, start, transitions


def regulated(**servo: Any) -> Any:
    """The procedure in mode "regulated"; the track may be held for 1 s (the fake's camera always sees it)."""
    servo.setdefault("track_hold_s", 1.0)
    p = load_procedure(str(ROOT / "configs/procedure.toml"))
    sv = msgspec.structs.replace(p.sample.servo, **servo)
    return msgspec.structs.replace(p, sample=msgspec.structs.replace(p.sample, mode="regulated", servo=sv))


class ServoStation:
    """Adds to a FakeStation: the stage's servo (each setpoint applied two cycles on, within the box and
    the speed cap; no setpoint for 0.1 s -> deadman), a head moving from the start of `sample`, a compliant
    wall that moves with it, and tool/track (25 Hz, 20 ms from exposure, seeded noise) while subscribed."""

    def __init__(self, st: FakeStation, k_n_per_mm: float = 1.0, amp_mm: tuple[float, float, float] = (2.0, 2.0, 3.0),
                 hz: float = 0.3, noise_mm: float = 0.05, seed: int = 1, track_delay: int = 0) -> None:
        self.st, self.r = st, st.r
        self.k, self.amp, self.hz, self.noise = k_n_per_mm, np.asarray(amp_mm), hz, noise_mm
        self.rng = np.random.default_rng(seed)
        self.t_motion: int | None = None
        self.servo: dict[str, Any] | None = None
        self.seen = 0  # node.published entries looked at
        self.servo_log: list[tuple[str, BaseServo]] = []  # (runner state, setpoint)
        # At the patient: t, true force, stage offset, head offset (station frame).
        self.truth: list[tuple[int, float, np.ndarray, np.ndarray]] = []
        self.extra_n = 0.0  # added to the wall force (an injected spike)
        self.wall_shift_mm = 0.0  # the wall moved away by this
        self.tracks_on, self.track_delay = True, track_delay  # delivered `track_delay` cycles late
        self.held_tracks: list[tuple[int, Any]] = []
        self.force_on = True
        self.end_servo_with: str | None = None  # the stage ends the servo on its own at the next step
        st._base = self._base_wrap(st._base)  # type: ignore[method-assign]
        st._advance = self._advance_wrap(st._advance)  # type: ignore[method-assign]
        st._end_base = self._end_wrap(st._end_base)  # type: ignore[method-assign]
        self._fake_force = st._force
        st._force = self._force  # type: ignore[method-assign]
        st._publish = self._publish_wrap(st._publish)  # type: ignore[method-assign]
        self.entry = st.entry()

    def head(self, t: int) -> np.ndarray:
        if self.t_motion is None:
            return np.zeros(3)
        s = (t - self.t_motion) * 1e-9
        return self.amp * np.sin(2 * math.pi * self.hz * s + np.array([0.0, 1.0, 2.0]))

    def head_v(self, t: int) -> np.ndarray:
        if self.t_motion is None:
            return np.zeros(3)
        s = (t - self.t_motion) * 1e-9
        return self.amp * 2 * math.pi * self.hz * np.cos(2 * math.pi * self.hz * s + np.array([0.0, 1.0, 2.0]))

    # --- the stage's servo ------------------------------------------------------------------------
    def _base_wrap(self, base: Any) -> Any:
        def wrapped(q: Any, c: Any) -> None:
            st = self.st
            if c.cmd == BaseCmd.SERVO:
                if st.b_status != BaseStatus.IDLE:
                    return st._error(q, "busy", st.b_status.value)
                self.servo = {"id": c.id, "center": st.offset.copy(), "travel": c.travel_mm, "speed": c.speed_mm_s,
                              "last": st.t}
                st.b_status = BaseStatus.MOVING
                return st._reply(q, st._base_reply(q, "accepted"))
            if c.cmd == BaseCmd.STOP and self.servo is not None:
                self._end("stopped")
                return st._reply(q, st._base_reply(q, "stopped"))
            return base(q, c)
        return wrapped

    def _end(self, reason: str, status: BaseStatus = BaseStatus.IDLE) -> None:
        st, sv = self.st, self.servo
        assert sv is not None
        self.servo = None
        st.b_status = status
        st.deliver("base_events", sample(st.node.keys.base_events, BaseEvent(
            stamp_ns=st.t, seq=0, kind=BaseEventKind.DONE, station=st.station, offset_mm=[float(v) for v in st.offset],
            cmd_id=sv["id"], cmd=BaseCmd.SERVO, client="task", reason=DoneReason(reason))))

    def _end_wrap(self, end: Any) -> Any:
        def wrapped(reason: str, status: BaseStatus = BaseStatus.IDLE) -> None:
            if self.servo is not None:
                return self._end(reason, status)
            return end(reason, status)
        return wrapped

    def _advance_wrap(self, advance: Any) -> Any:
        def wrapped() -> None:
            st = self.st
            advance()
            if self.t_motion is None and self.r.state == S.SAMPLE:
                self.t_motion = st.t
            pub = st.node.published
            newest = None
            for key, msg in pub[self.seen:]:
                if key.endswith("base/servo"):
                    self.servo_log.append((self.r.state.value, msg))
                    if self.servo is not None and msg.cmd_id == self.servo["id"]:
                        newest = msg
            self.seen = len(pub)
            if self.servo is None:
                return
            if self.end_servo_with is not None:
                self._end(self.end_servo_with)
                self.end_servo_with = None
                return
            if newest is None:
                if st.t - self.servo["last"] > 100_000_000:
                    self._end("deadman")
                return
            self.servo["last"] = st.t
            # Applied a cycle after it came in, so seen in a force reading two cycles (40 ms) after it was
            # sent: the platform's cycle plus the stage's own following, the regulator's actuator_delay_s.
            self.servo.setdefault("queue", []).append(newest)
            if len(self.servo["queue"]) < 2:
                return
            newest = self.servo["queue"].pop(0)
            c, tr = self.servo["center"], self.servo["travel"]
            goal = np.clip(np.asarray(newest.target_mm), c - tr, c + tr)
            step = goal - st.offset
            cap = self.servo["speed"] * st.dt * 1e-9
            n = float(np.linalg.norm(step))
            st.offset = st.offset + (step if n <= cap else step * cap / n)
        return wrapped

    # --- the head, the wall, the track ------------------------------------------------------------
    def _force(self) -> float:
        st = self.st
        if st.station != "patient":
            return float(self._fake_force())
        depth = float((st._offset_now() - self.entry) @ np.array([0.0, 0.0, 1.0]))
        wall = st.wall_mm + self.wall_shift_mm + float(self.head(st.t)[2])
        return min(40.0, self.k * max(0.0, depth - wall) + (self.extra_n if depth > wall - 1 else 0.0))

    def _publish_wrap(self, publish: Any) -> Any:
        def wrapped() -> None:
            st = self.st
            if not self.force_on and st.station == "patient" and self.r.state == S.SAMPLE:
                st.deliver = self._no_force(st.deliver)  # type: ignore[method-assign]
                try:
                    publish()
                finally:
                    del st.deliver
            else:
                publish()
            if st.station == "patient" and not (st.b_motion is not None and st.b_motion[5].cmd == BaseCmd.GOTO):
                self.truth.append((st.t, self._force(), st._offset_now().copy(), self.head(st.t)))
            self._track()
        return wrapped

    def _no_force(self, deliver: Any) -> Any:
        return lambda tag, item: None if tag == "force" else deliver(tag, item)

    def _track(self) -> None:
        st = self.st
        while self.held_tracks and self.held_tracks[0][0] <= st.t:
            st.deliver("track", self.held_tracks.pop(0)[1])
        if not self.r.track.active or st.station != "patient" or (st.t // st.dt) % 2:
            return
        te = st.t - st.dt  # the exposure, one step before the publish
        off_e = st.stage_offsets[-2][1] if len(st.stage_offsets) > 1 else st.offset
        p = OBJECTS["patient"] + self.head(te) - off_e + self.rng.normal(0.0, self.noise, 3)
        v = self.head_v(te) - (st.stage_offsets[-1][1] - off_e) / (st.dt * 1e-9)
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, p + v * st.dt * 1e-9
        tr = vm.Track(stamp_ns=st.t, seq=0, object_id="patient", frame_stamp_ns=te, measured_stamp_ns=te,
                      state=vm.TrackState.TRACKING if self.tracks_on else vm.TrackState.LOST,
                      pose_base=[float(x) for x in pose.reshape(-1)], velocity_mm_s=[float(x) for x in v],
                      position_std_mm=0.1, age_s=st.dt * 1e-9, tracked_s=1.0)
        if self.track_delay:
            self.held_tracks.append((st.t + self.track_delay * st.dt, sample(st.node.keys.tool_track, tr)))
        else:
            st.deliver("track", sample(st.node.keys.tool_track, tr))

    # --- what happened ------------------------------------------------------------------------------
    def contact(self) -> list[tuple[int, float, np.ndarray, np.ndarray]]:
        return [x for x in self.truth if x[1] > 0.0]


def _run(tmp_path: Path, hook: Any = None, **kw: Any) -> tuple[Any, FakeStation, ServoStation]:
    """A whole run (regulated) to its end: done, aborted, or faulted with the swab out; `hook(r, st, ss)`
    runs before every cycle (to inject a fault)."""
    r, st = make(tmp_path, params=regulated(), cfg=TaskParams(clock="sim"))
    ss = ServoStation(st, **kw)
    start(r, st)

    def ended() -> bool:
        if hook is not None:
            hook(r, st, ss)
        return r.state in (S.DONE, S.IDLE) or (r.state == S.FAULT and r.engine.gen is None and not r.ctx.entered)

    assert st.run(ended, 300), (r.state, r.last_error)
    return r, st, ss


def in_contact(r: Any, ss: ServoStation, n: int) -> bool:
    """Sampling, with at least `n` cycles of true contact so far."""
    return bool(r.state == S.SAMPLE and len(ss.contact()) >= n)


def test_regulated_sampling_holds_the_force_and_follows_the_moving_mouth(tmp_path: Path):
    """A 1 N/mm wall on a head moving 2-3 mm at 0.3 Hz on every axis: the run completes; during the strokes
    the true force stays in the window with a small error about the setpoint, never near the limit; the
    stage follows the mouth laterally (plus the strokes) and axially; setpoints go out only while sampling,
    and tool/track is subscribed only then."""
    r, st, ss = _run(tmp_path)
    assert r.state == S.DONE, r.last_error
    assert transitions(st)[-3:] == ["release", "home", "done"]
    sent = [s for _, s in ss.servo_log]
    assert sent and {state for state, _ in ss.servo_log} == {"sample"}
    assert len({s.cmd_id for s in sent}) == 1 and not r.track.active and r.track.declared == 1
    note = next(n for n in notes(st) if n.startswith("regulated strokes"))
    # The true force during the strokes: the fake's truth between the note's first stroke and the back-off.
    forces = [f for t, f, _, _ in ss.truth if f > 0]
    assert len(forces) > 150, note
    window = [0.3 <= f <= 1.5 for f in forces[25:-10]]
    assert sum(window) / len(window) >= 0.95, note
    assert max(forces) < 1.6, note
    # Lateral following: the stage's offset from the approach point against the head's, while in contact
    # (the strokes run along y for this axis, +z: x is the following alone).
    a = r.ctx.mouth.approach_offset
    touch = [(o - a, h) for _, f, o, h in ss.truth if f > 0.2]
    err_x = max(abs(o[0] - h[0]) for o, h in touch)
    stroke = [o[1] - h[1] for o, h in touch]
    assert err_x < 0.5, err_x
    assert max(stroke) - min(stroke) > 0.9 * r.params.sample.stroke_mm and min(stroke) > -0.5
    assert "0 re-seek" in note and "track held 0.00 s" in note


def test_a_force_spike_withdraws_and_holds_for_a_rearm(tmp_path: Path):
    """A force above the limit while regulating (the regulator or the supervisor, whichever reads it first):
    the servo is stopped, the run faults with over-force, the swab is withdrawn, re-arm required."""
    def spike(r: Any, st: FakeStation, ss: ServoStation) -> None:
        if in_contact(r, ss, 60):
            ss.extra_n = 1.5

    r, st, ss = _run(tmp_path, spike)
    assert transitions(st)[-3:] == ["fault", "withdrawing", "fault"] and "sample" in transitions(st)
    assert r.cause is not None and r.cause.kind == "over_force", r.cause
    assert st.depth_mm() < 0 and ss.servo is None  # withdrawn out of the mouth, the servo ended


def test_a_retract_backs_off_at_once_on_the_servo_then_the_over_force_path(tmp_path: Path):
    """A force climbing 0.2 N a cycle (a wall coming at the swab): the loop's trend retract fires before a
    reading reaches the limit; the very next setpoints back off along the axis at retract_speed_mm_s (30)
    until retract_mm (18, relative to the mouth) behind where it began, with no stop in between; then the
    servo stops and the over-force path withdraws (re-arm required)."""
    fc = load_procedure(ROOT / "configs" / "procedure.toml").sample.force_control

    def climb(r: Any, st: FakeStation, ss: ServoStation) -> None:
        if any("force loop retract" in n for n in notes(st)):
            ss.extra_n = 0.0
        elif in_contact(r, ss, 60):
            ss.extra_n += 0.2

    r, st, ss = _run(tmp_path, climb)
    assert r.cause is not None and r.cause.kind == "over_force" and "force loop retract" in r.cause.reason
    assert "backed off on the servo" in r.cause.reason, r.cause.reason
    assert transitions(st)[-3:] == ["fault", "withdrawing", "fault"] and st.depth_mm() < 0
    assert max(f for _, f, _, _ in ss.truth) < 2.0
    axis = r.ctx.mouth.axis
    # Axial, relative to the head (the loop backs off relative to the tracked mouth).
    sp = [(m.stamp_ns, float(axis @ (np.asarray(m.target_mm) - ss.head(m.stamp_ns))))
          for state, m in ss.servo_log if state == "sample"]
    last = [x for x in sp if x[0] >= sp[-1][0] - round(1.5e9)]  # the back-off is the loop's last second
    k = int(np.argmax([d for _, d in last]))  # the deepest of them: where it begins
    back = last[k:]
    assert back[0][1] - back[-1][1] >= fc.retract_mm - 0.5, back[:3]
    speeds = [(a[1] - b[1]) / ((b[0] - a[0]) * 1e-9) for a, b in itertools.pairwise(back) if b[0] > a[0]]
    assert max(speeds) <= fc.retract_speed_mm_s * 1.05 and max(speeds) >= 0.9 * fc.retract_speed_mm_s, speeds


def test_silent_force_readings_retract_as_an_over_force(tmp_path: Path):
    """No force reading within max_age_s while regulating: the same path as an over-force."""
    def silence(r: Any, st: FakeStation, ss: ServoStation) -> None:
        if in_contact(r, ss, 60):
            ss.force_on = False

    r, st, _ = _run(tmp_path, silence)
    assert transitions(st)[-3:] == ["fault", "withdrawing", "fault"]
    assert r.cause is not None and r.cause.kind == "over_force" and "no force reading" in r.cause.reason


def test_lost_contact_seeks_once_again_then_aborts(tmp_path: Path):
    """The wall recedes 10 mm (4 mm the loop now follows within lost_after_s): contact lost, one re-seek finds
    it, the run completes. It recedes 40 mm: the re-seek finds nothing within its travel, the run aborts
    (withdrawn, homed)."""
    for shift, done in ((10.0, True), (40.0, False)):
        def recede(r: Any, st: FakeStation, ss: ServoStation, shift: float = shift) -> None:
            if in_contact(r, ss, 80):
                ss.wall_shift_mm = shift

        r, st, _ = _run(tmp_path / str(shift), recede)
        assert sum("seeking again" in n for n in notes(st)) == 1, notes(st)
        if done:
            assert r.state == S.DONE, r.last_error
        else:
            assert r.state == S.IDLE and "lost_contact" in (r.last_error or ""), r.last_error
            assert "aborting" in transitions(st) and st.depth_mm() < 0


def test_a_lost_track_holds_the_lateral_setpoint_then_aborts(tmp_path: Path):
    """The track says `lost` for 0.4 s: the mouth's lateral following holds (the strokes go on), the force is
    still regulated, then the loop follows again and completes. Lost for good: after track_hold_s, abort."""
    for span_s, done in ((0.4, True), (None, False)):
        lost: list[int] = []

        def blink(r: Any, st: FakeStation, ss: ServoStation, span_s: float | None = span_s,
                  lost: list[int] = lost) -> None:
            if in_contact(r, ss, 60) and not lost:
                lost.append(st.t)
                ss.tracks_on = False
            if lost and span_s is not None and st.t - lost[0] > span_s * 1e9:
                ss.tracks_on = True

        r, st, ss = _run(tmp_path / str(span_s), blink)
        assert any("holding the lateral setpoint" in n for n in notes(st)), notes(st)
        held = [s for _, s in ss.servo_log if lost[0] + 0.15e9 < s.stamp_ns < lost[0] + 0.35e9]
        # The following (x here: the strokes run along y) frozen while held.
        assert held and max(abs(s.target_mm[0] - held[0].target_mm[0]) for s in held) < 1e-9
        if done:
            assert r.state == S.DONE, r.last_error
        else:
            assert r.state == S.IDLE and "track_lost" in (r.last_error or ""), r.last_error


def test_a_servo_ended_by_the_stage_fails_the_step(tmp_path: Path):
    """The stage ends the servo on its own (its setpoint deadman): the step fails and the run aborts with the
    swab withdrawn; an e-stop during the servo faults the run."""
    def deadman(r: Any, st: FakeStation, ss: ServoStation) -> None:
        if in_contact(r, ss, 40) and len(ss.contact()) == 40:
            ss.end_servo_with = "deadman"

    r, st, _ = _run(tmp_path / "deadman", deadman)
    assert r.state == S.IDLE and "the servo ended: deadman" in (r.last_error or ""), r.last_error
    assert st.depth_mm() < 0

    r, st = make(tmp_path / "estop", params=regulated(), cfg=TaskParams(clock="sim"))
    ss = ServoStation(st)
    start(r, st)
    assert st.run(lambda: in_contact(r, ss, 40), 300)
    st.estop()
    assert r.state == S.FAULT and ss.servo is None


def test_the_same_inputs_give_the_same_setpoints_whatever_the_tracks_arrival(tmp_path: Path):
    """Runs on the same seed, one with every track delivered a cycle (20 ms, inside the 30 ms margin) late:
    the same setpoints bit for bit; three cycles late (past the margin) they differ."""
    runs = []
    for delay in (0, 0, 1, 3):
        r, _, ss = _run(tmp_path / f"{len(runs)}", track_delay=delay)
        assert r.state == S.DONE, r.last_error
        runs.append([msgspec.json.encode(s) for _, s in ss.servo_log])
    assert len(runs[0]) > 200 and runs[0] == runs[1] == runs[2]
    assert runs[3] != runs[0]  # 60 ms late, past the margin: some cycle saw fewer tracks (the margin is why)
