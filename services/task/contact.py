"""The force-regulated sampling: the stage servoed once per force reading, on the wall and after the mouth.

`sample_regulated` (mode "regulated", docs/task-machine.md "Regulated sampling"): a guarded insertion at the
fine speed to `[sample.servo] seek_mm` short of the nominal wall, then one `servo` motion of the stage with one
setpoint per fresh `tool/force` reading: the axial depth from the regulator (forcectl.py), the lateral position
from the tracked mouth's displacement since go_to_patient located it (mouthmotion.py, fed from `tool/track`)
plus the stroke. Every decision is taken from message stamps (the reading's is the cycle's time), so a replay
that feeds the same inputs takes the same ones. The stage does every translation, the arm holds its survey pose.
"""

from __future__ import annotations

import hashlib
import logging
import math
import struct
from typing import Any

import numpy as np

from services.interfaces.platform import BaseCmd, BaseEventKind, BaseReply, BaseRequest, BaseServo

from . import moves as mv
from .context import RunContext
from .forcectl import Decision, ForceRegulator, Reading
from .guarded import guarded_path
from .mouthmotion import MouthFeed
from .ops import Publish, Query, Step, StepFailed, Until, Wait
from .world import Scan, World

log = logging.getLogger(__name__)

TRACK = frozenset({"track"})  # the on-demand feed the loop reads (inputs.ON_DEMAND)
# After the escape's setpoint reached the retract depth, the stage (about 60-100 ms behind) gets this long to get there.
ESCAPE_WAIT_S = 0.3


def servo_done(w: World, cmd_id: str) -> Any:
    """The base/events `done` of the servo motion `cmd_id` (None while it runs)."""
    for ev in reversed(w.base_events):
        if ev.cmd_id == cmd_id and ev.kind == BaseEventKind.DONE:
            return ev
    return None


def keeping(q: Query) -> Step:
    """A query's reply while the track stays subscribed (a bare query's wait reads no feed)."""
    keep = Until(lambda _w: None, 3600.0, "the track kept", feeds=TRACK)
    _op, value, exc = yield Wait([q, keep])
    if exc is not None:
        raise exc
    return value


def lateral(axis: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.asarray(v - axis * float(axis @ v))


def sample_regulated(r: RunContext) -> Step:
    sp, fc, sv, mo = r.params.sample, r.params.sample.force_control, r.params.sample.servo, r.params.motion
    assert r.mouth is not None
    r.entered = True  # from here on, any abort or fault first withdraws along the mouth axis
    axis = r.mouth.axis
    fast = sp.approach_mm + sp.nominal_depth_mm - sv.seek_mm
    since = r.mark  # the mouth is tracked from the insertion's start
    hit = yield from guarded_path(r, mv.along(axis, [(fast, mo.base_speed_mm_s)]), "force_hist",
                                  lambda f: f.force_n >= fc.contact_n, "first contact", feeds=TRACK)
    if hit is not None:
        r.note(f"contact during the insertion at {r.mouth.insertion_mm(r.base_offset):.1f} mm past the entry "
               f"({hit.force_n:.2f} N): regulating from there")
    req = BaseRequest(**mv.header(r), cmd=BaseCmd.SERVO, client=mv.CLIENT, travel_mm=sv.travel_mm,
                      speed_mm_s=fc.max_speed_mm_s)
    rep = yield from keeping(Query(r.keys.base_cmd, req, BaseReply, r.params.timeouts.query_s, motion=True))
    mv.apply_base_reply(r, rep, "servo", motion=False)
    if rep.result != "accepted":
        raise StepFailed("base_interrupted", f"base servo answered {rep.result}")
    loop = Loop(r, req.id, since)
    yield from loop.run()


class Loop:
    """One servo motion: regulate, stroke, back off; fails the step on any decision that ends it."""

    def __init__(self, r: RunContext, cmd_id: str, since_ns: int) -> None:
        assert r.mouth is not None
        self.r, self.cmd_id, self.sp = r, cmd_id, r.params.sample
        self.fc, self.sv = self.sp.force_control, self.sp.servo
        self.axis = r.mouth.axis
        self.home = r.mouth.approach_offset  # the lateral frame's origin: on the mouth axis as located
        self.t0 = r.mark
        self.depth0 = float(self.axis @ (r.base_offset - self.home))  # axial, where the servo starts
        self.lat = lateral(self.axis, r.base_offset - self.home)  # the lateral setpoint, from the axis
        self.reg = ForceRegulator(self.fc, self.sp.force_limit_n, self.t0, 0.0)
        # From the insertion's start: the tip camera loses the bite block's marker ~80 mm past the entry, before
        # the servo starts (the tracks of the last 0.5 s before it are coasting or lost, none usable).
        self.feed = MouthFeed(r, since_ns)
        self.ref = r.mouth_seen_mm
        self.d = np.zeros(3)  # the mouth's displacement from where it was located (held while not tracked)
        u = np.cross(self.axis, [0.0, 0.0, 1.0]) if abs(self.axis[2]) < 0.9 else np.cross(self.axis, [1.0, 0, 0])
        self.stroke_dir = u / np.linalg.norm(u)
        self.reseeks, self.held_s = 0, 0.0
        self.hold_since: int | None = None  # since when no usable track (the lateral setpoint held)
        self.phase = "seek"  # seek (and regulate up to the setpoint), strokes, back; escape (the retract)
        self.contact_ns: int | None = None
        self.stroke, self.stroke_mm, self.dwell_s = 0, 0.0, 0.0
        self.back_rel: float | None = None  # the back-off's depth relative to the mouth, and its goal
        self.back_to = 0.0
        self._depth = 0.0  # the axial setpoint of the last cycle, from where the servo started
        self.stats: list[float] = []  # the readings during the strokes
        # Every setpoint sent, hashed: the loop's note carries it, so a replay proves the same setpoints bit for bit.
        self.digest, self.sent = hashlib.sha256(), 0
        self.why = ""  # the regulator's retract reason (phase "escape")
        self.escape_ns: int | None = None
        self.there_ns: int | None = None  # when the escape's setpoint reached the regulator's retract depth

    def run(self) -> Step:
        r, fc = self.r, self.fc
        # One scan for the whole loop (each reading is looked at once), from after the last reading taken.
        scan = Scan(self.t0 + 1, None, lambda m: m.stamp_ns)
        last = self.t0

        def ready(w: World) -> Any:
            ev = servo_done(w, self.cmd_id)
            return ("done", ev) if ev is not None else (None if (f := scan(w.force_hist)) is None else ("f", f))

        while True:
            scan.since = last + 1

            try:
                kind, x = yield Until(ready, fc.max_age_s, "a fresh force reading", feeds=TRACK)
            except StepFailed as f:
                if f.code != "timeout":
                    raise
                raise StepFailed("over_force", f"retract: no force reading within {fc.max_age_s} s ({f.message})"
                                 ) from f
            if kind == "done":
                raise StepFailed(mv.DEVICE_CODES.get(str(x.reason), "base_interrupted"),
                                 f"the servo ended: {x.reason} {x.detail}".strip())
            mv.mark(r, x.stamp_ns)
            dt = (x.stamp_ns - last) * 1e-9
            last = x.stamp_ns
            if (x.stamp_ns - self.t0) * 1e-9 > self.sv.timeout_s:
                raise StepFailed("timeout", f"regulated sampling not done within {self.sv.timeout_s:.0f} s "
                                 f"(stroke {self.stroke} of {self.sp.strokes}, phase {self.phase})")
            target, vel, done = self.cycle(x, dt)
            self.digest.update(struct.pack("<q6d", x.stamp_ns, *target, *vel))
            self.sent += 1
            yield Publish(r.keys.base_servo, BaseServo(
                stamp_ns=x.stamp_ns, seq=r.svc.seq(r.keys.base_servo), cmd_id=self.cmd_id, client=mv.CLIENT,
                target_mm=[float(v) for v in target], velocity_mm_s=[float(v) for v in vel]))
            if done:
                break
        self.report(last)
        yield from mv.base(r, "stop", motion=False)
        ev = yield Until(lambda w: servo_done(w, self.cmd_id), r.params.timeouts.query_s, "the servo's end")
        mv.mark(r, ev.stamp_ns)
        if self.phase == "escape":
            back = float(self.axis @ (self.r.base_offset - self.home)) - self.depth0 - self.reg.start_rel_mm
            raise StepFailed("over_force", f"force loop retract: {self.why} (backed off on the servo; the stage "
                             f"{-back:.1f} mm short of where the servo started)")

    def cycle(self, f: Any, dt: float) -> tuple[np.ndarray, np.ndarray, bool]:
        """One reading: the setpoint (stage offset), its velocity, and whether the back-off is complete."""
        sp, sv, axis, t = self.sp, self.sv, self.axis, int(f.stamp_ns)
        est = self.feed.estimate(self.r.world, t)
        if est is None:
            if self.hold_since is None:
                self.hold_since = t
                if (c := self.feed.centre()) is not None and self.ref is not None:
                    self.d = c - self.ref  # held at the tracked sway's centre
                self.r.note(f"no usable track of {sp.object_id}: holding the lateral setpoint (at most "
                            f"{sv.track_hold_s:g} s; {self.feed.why()})")
            elif (t - self.hold_since) * 1e-9 > sv.track_hold_s:
                raise StepFailed("track_lost", f"no usable track of {sp.object_id} for {sv.track_hold_s:g} s "
                                 f"({self.feed.why()})")
            ff = None
        else:
            if self.hold_since is not None:
                self.held_s += (t - self.hold_since) * 1e-9
                self.hold_since = None
            pos, v = est
            if self.ref is None:
                self.ref = pos  # never located (a test's context): follow it from here
            self.d = pos - self.ref
            ff = float(axis @ v)
        cmd = self.reg.step(t, Reading(t, float(f.force_n)), ff)
        # (While backing off after the strokes the regulator's own depth is not the setpoint: only the readings.)
        if cmd.decision is Decision.RETRACT and self.phase not in ("escape", "back"):
            # Back off at once on the servo itself (the regulator's retract: retract_mm at retract_speed_mm_s,
            # faster than the head comes), then stop and take the over-force path (docs/safety.md).
            self.phase, self.why, self.escape_ns = "escape", cmd.reason, t
            self.r.note(f"force loop retract: {cmd.reason}; backing off {self.fc.retract_mm:g} mm at "
                        f"{self.fc.retract_speed_mm_s:g} mm/s on the servo")
        if self.phase == "escape":
            return self._escape(cmd, t, dt)
        if cmd.decision is Decision.LOST_CONTACT and self.phase != "back":
            if self.reseeks:
                raise StepFailed("lost_contact", f"contact lost again after a re-seek: {cmd.reason}")
            self.reseeks += 1
            self.r.note(f"contact lost ({cmd.reason}): seeking again")
            self.reg = ForceRegulator(self.fc, sp.force_limit_n, t, cmd.depth_mm)
            self.phase = "seek"
        # The setpoint carries the mouth's velocity, not the law's: the platform and the stage move a setpoint
        # on along its velocity, and the law's output jumps with every reading (docs/task-machine.md).
        depth, v_ax, done = cmd.depth_mm, cmd.feedforward_mm_s, False
        if self.phase != "back":
            self._strokes(f, cmd, t, dt)
        if self.phase == "back":
            if f.force_n >= sp.force_limit_n:
                raise StepFailed("over_force", f"force {f.force_n:.2f} N at the limit while backing off")
            mouth_ax = float(axis @ self.d)
            if self.back_rel is None:
                self.back_rel = self._depth - mouth_ax
                self.back_to = self.back_rel - sv.standoff_mm
            step = self.r.params.motion.base_speed_mm_s * dt
            self.back_rel = max(self.back_to, self.back_rel - step)
            depth = self.back_rel + mouth_ax
            v_ax = (depth - self._depth) / dt if dt > 0 else 0.0
            done = self.back_rel <= self.back_to
        self._depth = depth
        # Held (no usable track): the mouth's last displacement stays, the strokes go on about it.
        want = lateral(axis, self.d) + self.stroke_dir * self.stroke_mm
        move = want - self.lat
        cap = sv.lateral_speed_mm_s * dt
        n = float(np.linalg.norm(move))
        if n > cap:
            move = move * (cap / n)
        self.lat = self.lat + move
        v_lat = move / dt if dt > 0 else np.zeros(3)
        target = self.home + axis * (self.depth0 + depth) + self.lat
        return target, axis * v_ax + v_lat, done

    def _escape(self, cmd: Any, t: int, dt: float) -> tuple[np.ndarray, np.ndarray, bool]:
        """The retract's back-off: the regulator's depth (latched RETRACT) at its velocity, lateral held; over once
        the stage is there (or escape_wait_s after the setpoint got there: the stage's own lag)."""
        axis = self.axis
        self._depth = cmd.depth_mm
        target = self.home + axis * (self.depth0 + cmd.depth_mm) + self.lat
        there = self.reg.depth_mm - self.reg.mouth_mm <= self.reg.retract_to_mm + 1e-6
        if there and self.there_ns is None:
            self.there_ns = t
        measured = float(axis @ (self.r.base_offset - target))
        done = self.there_ns is not None and (measured <= 0.5 or (t - self.there_ns) * 1e-9 >= ESCAPE_WAIT_S)
        return target, axis * cmd.velocity_mm_s, done

    def _strokes(self, f: Any, cmd: Any, t: int, dt: float) -> None:
        """Start the strokes once regulated at the setpoint; count each stroke's dwell while in contact."""
        sp, fc = self.sp, self.fc
        if cmd.decision is Decision.REGULATE and self.contact_ns is None:
            self.contact_ns = t
        if self.phase == "seek" and self.contact_ns is not None and cmd.decision is Decision.REGULATE and (
                f.force_n >= fc.setpoint_n or (t - self.contact_ns) * 1e-9 >= 1.0):
            self.phase = "strokes"
        if self.phase != "strokes":
            return
        self.stats.append(float(f.force_n))
        goal = sp.stroke_mm if self.stroke % 2 == 0 else 0.0
        step = self.r.params.motion.slow_speed_mm_s * dt
        self.stroke_mm += max(-step, min(step, goal - self.stroke_mm))
        if cmd.decision is Decision.REGULATE and f.force_n >= sp.force_min_n:
            self.dwell_s += dt
        if self.dwell_s >= sp.dwell_s and abs(goal - self.stroke_mm) < 1e-9:
            self.stroke += 1
            self.dwell_s = 0.0
            if self.stroke >= sp.strokes:
                self.phase = "back"

    def report(self, t_ns: int) -> None:
        sp, fc, s = self.sp, self.fc, self.stats
        if self.hold_since is not None:
            self.held_s += (t_ns - self.hold_since) * 1e-9
        if not s:
            return
        inside = sum(sp.force_min_n <= x <= sp.force_max_n for x in s) / len(s)
        rms = math.sqrt(sum((x - fc.setpoint_n) ** 2 for x in s) / len(s))
        self.r.note(f"regulated strokes: {len(s)} readings, {100 * inside:.1f} % in {sp.force_min_n}-"
                    f"{sp.force_max_n} N, RMS {rms:.3f} N about {fc.setpoint_n} N, peak {max(s):.2f} N; "
                    f"track held {self.held_s:.2f} s, {self.reseeks} re-seek(s); {self.sent} setpoints, sha256 "
                    f"{self.digest.hexdigest()[:16]}")
