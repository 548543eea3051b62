"""One trial patient on its own stack: start, run the whole procedure, collect the run's inputs and the truth."""

from __future__ import annotations

import contextlib
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import zenoh

from services.common.bus import BusConfig, open_session, request
from services.common.keys import Keys
from services.common.messages import CodecError, decode
from services.interfaces.sim import WorldState
from services.interfaces.task import Start, TaskEvent, TaskReply, TaskState, TaskStateName
from services.interfaces.toolhead import ForceReading, Track
from services.record.recorder import Recorder
from services.stack.config import load_stack
from services.stack.launcher import Stack

# While these run the collector subscribes to tool/track (made only while someone subscribes, so the tracking
# is measured where the sampling needs it without making the tool head track through the whole run).
TRACK_STATES = {TaskStateName.SAMPLE, TaskStateName.RETRACT}
ENDS = {TaskStateName.DONE, TaskStateName.IDLE}
FAULT_SETTLE_S = 60.0  # after a fault: the automatic withdrawal's end (swab out of the mouth), at most this


class Collector:
    """What one run leaves on the bus, as compact rows, appended by the callbacks (no work there)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self.cv = threading.Condition()
        self.events: list[dict[str, Any]] = []
        self.states: list[dict[str, Any]] = []
        self.world: list[dict[str, Any]] = []
        self.force: list[tuple[int, float]] = []
        self.tracks: list[dict[str, Any]] = []
        self.swabs: list[dict[str, Any]] = []  # the newest world's swabs
        self.decode_errors = 0
        self.track_sub: zenoh.Subscriber | None = None
        self.subs = [session.declare_subscriber(keys.task_events, self._event),
                     session.declare_subscriber(keys.task_state, self._state),
                     session.declare_subscriber(keys.sim_world, self._world),
                     session.declare_subscriber(keys.tool_force, self._force)]

    def _dec(self, s: zenoh.Sample, typ: type) -> Any:
        try:
            return decode(s.payload.to_bytes(), typ)
        except CodecError:
            self.decode_errors += 1
            return None

    def _event(self, s: zenoh.Sample) -> None:
        ev = self._dec(s, TaskEvent)
        if ev is None:
            return
        row = {"t_ns": ev.stamp_ns, "kind": str(ev.kind), "dest": ev.dest.value if ev.dest else None,
               "trigger": ev.trigger, "reason": ev.reason}
        with self.cv:
            self.events.append(row)
            self.cv.notify_all()

    def _state(self, s: zenoh.Sample) -> None:
        st = self._dec(s, TaskState)
        if st is None:
            return
        row = {"t_ns": st.stamp_ns, "state": st.state.value, "run_id": st.run_id, "last_error": st.last_error,
               "swab_in_mouth": st.swab_in_mouth, "elapsed_s": st.elapsed_s}
        with self.cv:
            self.states.append(row)
            self.cv.notify_all()

    def _world(self, s: zenoh.Sample) -> None:
        w = self._dec(s, WorldState)
        if w is None:
            return
        mk = next((m.pose_world for m in w.markers if m.object == "patient"), None)
        pt = w.patient
        row = {"t_ns": w.stamp_ns, "force_n": w.tool.force_n, "contact": w.tool.contact,
               "sensor_n": w.tool.sensor_force_n, "base": w.base.pose_world, "marker": mk,
               "wall_n": pt.wall_normal_n if pt else None, "offset_mm": pt.offset_mm if pt else None,
               "penetration_mm": pt.penetration_mm if pt else None}
        swabs = [{"id": sw.id, "status": str(sw.status), "sampled": sw.sampled, "broken": sw.broken,
                  "tube": sw.tube, "contact_s": sw.sample_contact_s, "peak_n": sw.peak_force_n} for sw in w.swabs]
        with self.cv:
            self.world.append(row)
            self.swabs = swabs

    def _force(self, s: zenoh.Sample) -> None:
        f = self._dec(s, ForceReading)
        if f is not None:
            with self.cv:
                self.force.append((f.stamp_ns, f.force_n))

    def _track(self, s: zenoh.Sample) -> None:
        t = self._dec(s, Track)
        if t is not None:
            with self.cv:
                self.tracks.append({"t_ns": t.stamp_ns, "object": t.object_id, "state": str(t.state),
                                    "pose": t.pose_base, "velocity": t.velocity_mm_s})

    def follow_tracks(self, want: bool) -> None:
        """Declared and undeclared on the caller's thread, never in a callback."""
        if want and self.track_sub is None:
            self.track_sub = self.session.declare_subscriber(self.keys.tool_track, self._track)
        elif not want and self.track_sub is not None:
            self.track_sub.undeclare()
            self.track_sub = None

    def close(self) -> None:
        self.follow_tracks(False)
        for s in self.subs:
            s.undeclare()

    def snapshot(self) -> dict[str, Any]:
        with self.cv:
            return {"events": list(self.events), "states": list(self.states), "world": list(self.world),
                    "force": list(self.force), "tracks": list(self.tracks), "swabs": list(self.swabs),
                    "decode_errors": self.decode_errors}


def _wait_end(col: Collector, max_time_s: float) -> str:
    """Follows the run by its transitions until it ends: done, idle (after an abort), or fault with the swab
    out of the mouth (the automatic withdrawal ended) or FAULT_SETTLE_S after the fault."""
    deadline = time.monotonic() + max_time_s
    fault_since: float | None = None
    while True:
        with col.cv:
            col.cv.wait(timeout=0.2)
            dests = [e["dest"] for e in col.events if e["kind"] == "transition" and e["dest"]]
            in_mouth = col.states[-1]["swab_in_mouth"] if col.states else True
        state = TaskStateName(dests[-1]) if dests else None
        col.follow_tracks(state in TRACK_STATES)
        now = time.monotonic()
        if state in ENDS:
            return "ended"
        if state == TaskStateName.FAULT:
            fault_since = fault_since or now
            if not in_mouth or now - fault_since > FAULT_SETTLE_S:
                return "ended"
        else:
            fault_since = None
        if now > deadline:
            return "timeout"


def run_patient(cfg_dir: Path, log_dir: Path, endpoint: str, name: str, max_time_s: float,
                extra: dict[str, list[str]] | None = None, record: Path | None = None) -> dict[str, Any]:
    """The stack up, one run of the procedure (recorded to `record` as MCAP if given), the stack down: the
    collected rows and timings. A recorder subscribes to everything, so the tool head then detects and tracks
    at the camera rate through the whole run (as in `make demo`)."""
    t0 = time.monotonic()
    st = Stack(load_stack(cfg_dir), cfg_dir, "sim", log_dir, endpoint, extra)
    try:
        st.start()
    except BaseException:
        st.stop()
        raise
    up_s = time.monotonic() - t0
    codes: dict[str, int] = {}
    try:
        data = _one_run(endpoint, name, max_time_s, record)
    finally:
        codes = st.stop()
    data.update({"up_s": up_s, "exit_codes": codes})
    return data


def _one_run(endpoint: str, name: str, max_time_s: float, record: Path | None) -> dict[str, Any]:
    session = open_session(BusConfig(connect=[endpoint]))
    keys = Keys("swab")
    col = Collector(session, keys)
    ending = "not started"
    run_id = ""
    t_run = time.monotonic()
    try:
        with contextlib.ExitStack() as rec:
            if record is not None:
                rs = open_session(BusConfig(connect=[endpoint]))
                rec.callback(rs.close)
                rec.enter_context(Recorder(rs, record, prefix=keys.prefix))
            rep = request(session, keys.task_cmd, Start(id=f"trial-{uuid.uuid4().hex[:8]}", seq=0,
                                                         stamp_ns=time.time_ns(), sample_id=name, patient_id=name),
                          TaskReply)
            if not rep.accepted:
                ending = f"start refused: {rep.reason}"
            else:
                run_id = rep.state.run_id or ""
                ending = _wait_end(col, max_time_s)
    finally:
        wall_s = time.monotonic() - t_run
        col.close()
        data = col.snapshot()
        session.close()
    data.update({"ending": ending, "run_id": run_id, "wall_s": wall_s})
    return data
