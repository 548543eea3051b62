"""The world's state as the ground-truth message `WorldState` (what `sim/world` publishes)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from services.interfaces.sim import (
    BaseTruth,
    MarkerPose,
    PatientTruth,
    RobotTruth,
    SwabTruth,
    ToolTruth,
    WorldState,
)

if TYPE_CHECKING:
    from .world import Swab, World

_replace = msgspec.structs.replace


def snapshot(w: World, stamp_ns: int, seq: int) -> WorldState:
    """The world now. Parts whose inputs did not change since the last call are the same (immutable by
    convention) objects as then: a world at rest is mostly published, not recomputed."""
    base, tip_w, _ = w.poses()
    cache = w.snap_cache
    shape = (w.tip_base.tobytes(), w.alpha_model.tobytes())
    # The model's tip depends on the shape alone, not on where the stage carries it (it moves most of a run).
    error = _cached(cache, "model error", shape, lambda: _model_tip_error(w))
    robot = _cached(cache, "robot", (*shape, base.tobytes(), w.alpha_true.tobytes()), lambda: _robot(w, tip_w, error))
    st = w.stage
    bkey = (base.tobytes(), st.name, st.moving, np.asarray(st.pos, dtype=np.float64).tobytes())
    base_truth = _cached(cache, "base", bkey, lambda: BaseTruth(
        station=st.name, pose_world=_flat(base), offset_mm=st.offset().tolist(), moving=st.moving))
    mkey = tuple((mk.id, mk.object, mk.size_mm, mk.pose.tobytes()) for mk in w.markers)
    markers = _cached(cache, "markers", mkey, lambda: [
        MarkerPose(id=mk.id, object=mk.object, size_mm=mk.size_mm, pose_world=_flat(mk.pose)) for mk in w.markers])
    held = w.held()
    return WorldState(
        stamp_ns=stamp_ns, seq=seq, robot=_replace(robot, motor_stamp_ns=w.motor_stamp_ns, motor_seq=w.motor_seq),
        base=base_truth,
        tool=ToolTruth(pump_on=w.pump_on, vent_open=w.vent_open, pressure_kpa=float(w.pressure),
                       sealed=w.sealed, holding=None if held is None else held.id,
                       force_n=_force(w.force), contact=w.contact,
                       sensor_force_n=None if w.load_cell is None else _force(w.load_cell.reading)),
        swabs=[_cached(cache, f"swab {s.id}", _swab_key(s), lambda s=s: swab_truth(s)) for s in w.swabs],
        markers=markers, collisions=w.collisions, last_collision=w.last_collision, events=list(w.events),
        patient=patient_truth(w),
    )


def patient_truth(w: World) -> PatientTruth | None:
    """The moving patient and the wall's contact; None for a still patient against the spring wall."""
    pt = w.patient
    if pt.motion is None and w.wall is None:
        return None
    wc = w.wall_contact
    return PatientTruth(
        t_s=min(pt.t_s, 86_400.0), pose_world=_flat(pt.pose), offset_mm=pt.offset.tolist(),
        velocity_mm_s=np.clip(pt.velocity, -1000.0, 1000.0).tolist(), target_mm=pt.target[0].tolist(),
        penetration_mm=0.0 if wc is None else min(max(wc.penetration_mm, -10_000.0), 10_000.0),
        wall_normal_n=0.0 if wc is None else _force(wc.normal_n),
        wall_friction_n=0.0 if wc is None else _force(float(np.linalg.norm(wc.friction_n))),
    )


def _force(f: float) -> float:
    return min(max(float(f), -1000.0), 1000.0)


def same_truth(a: WorldState, b: WorldState) -> bool:
    """Whether two snapshots tell the same truth: equal but for their stamps and the motor state they name."""
    return _replace(a, stamp_ns=b.stamp_ns, seq=b.seq, robot=_replace(
        a.robot, motor_stamp_ns=b.robot.motor_stamp_ns, motor_seq=b.robot.motor_seq)) == b


class RestThinning:
    """Which snapshots `sim/world` sends: every one (publish_hz) while the truth changes or anything touches,
    one in rest_publish_hz once it has been unchanged for rest_after_s.

    A change goes out at the next publish step, as at full rate; at rest the simulated sensors' readings
    (made from sim/world by the tool head) keep fresh stamps within their timeouts.
    """

    def __init__(self, rate_hz: float, publish_hz: float, rest_publish_hz: float, rest_after_s: float) -> None:
        self.every = max(1, round(rate_hz / publish_hz))  # physics steps per snapshot
        self.rest_every = self.every * max(1, round(rate_hz / rest_publish_hz / self.every))  # on the publish grid
        self.quiet_steps = round(rest_after_s * rate_hz)
        self._told: WorldState | None = None  # the last truth checked and sent
        self._changed_at = 0  # the step of the last change of the truth (or of a contact, a moving stage)

    def quiet(self, k: int) -> bool:
        """Whether step k is past rest_after_s of an unchanged truth: only the rest publish steps send."""
        return k - self._changed_at >= self.quiet_steps

    def idle_steps(self, k: int) -> int:
        """For a world that stays as the last snapshot given to `due` showed it: how many steps from step k on
        send nothing (those before the next publish step, or once quiet, the next rest publish step)."""
        period = self.rest_every if self.quiet(k) else self.every
        return -(-k // period) * period - k

    def due(self, k: int, snap: WorldState) -> bool | None:
        """For the snapshot of step k: None (not sent), False (send, a new truth: checked), True (send, the
        same truth as the last one checked)."""
        same = self._told is not None and same_truth(self._told, snap)
        # Anything touching keeps the full rate even while still: the force is a safety input.
        if not same or snap.tool.contact is not None or snap.tool.force_n != 0.0 or snap.base.moving:
            self._changed_at = k
        if self.quiet(k) and k % self.rest_every != 0:
            return None
        if not same:
            self._told = snap
        return same


def _flat(T: Any) -> list[float]:
    """g.flat (the same floats): a float64 array's own list."""
    return list(np.asarray(T, dtype=np.float64).reshape(-1).tolist())


def _cached(cache: dict[str, tuple[Any, Any]], name: str, key: Any, make: Any) -> Any:
    hit = cache.get(name)
    if hit is None or hit[0] != key:
        hit = (key, make())
        cache[name] = hit
    return hit[1]


def _model_tip_error(w: World) -> float:
    # m.fk's tip: the last of the section frames (bit for bit, sim/frames.py).
    return float(np.linalg.norm(w.tip_base[:3, 3] - w.robot.frames(w.alpha_model)[-1][:3, 3]))


def _robot(w: World, tip_w: np.ndarray, model_tip_error_mm: float) -> RobotTruth:
    return RobotTruth(
        motor_stamp_ns=w.motor_stamp_ns, motor_seq=w.motor_seq,
        alpha_model_rad=[float(a) for a in w.alpha_model], alpha_true_rad=[float(a) for a in w.alpha_true],
        tip_pose_base=_flat(w.tip_base), tip_pose_world=_flat(tip_w),
        camera_pose_world=_flat(tip_w @ w.model.camera),
        model_tip_error_mm=model_tip_error_mm,
    )


def _swab_key(s: Swab) -> tuple[Any, ...]:
    return (s.status, s.pose.tobytes(), s.length, s.broken, s.head, s.tube, s.insertion, s.bend_deg,
            s.sampled, s.contact_s, s.peak_force)


def swab_truth(s: Swab) -> SwabTruth:
    return SwabTruth(
        id=s.id, status=s.status, pose_world=_flat(s.pose), length_mm=s.length, broken=s.broken,
        head=s.head, tube=s.head.tube if s.head is not None else s.tube, insertion_mm=s.insertion,
        bend_deg=s.bend_deg, sampled=s.sampled, sample_contact_s=min(s.contact_s, 86_400.0),
        peak_force_n=float(min(s.peak_force, 1000.0)),
    )
