"""The world's state as the ground-truth message `WorldState` (what `sim/world` publishes)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from services.interfaces.sim import BaseTruth, MarkerPose, RobotTruth, SwabTruth, ToolTruth, WorldState
from services.robot_model import model as m
from services.station import geometry as g

if TYPE_CHECKING:
    from .world import Swab, World


def snapshot(w: World, stamp_ns: int, seq: int) -> WorldState:
    base = w.stage.base_pose()
    tip_w = base @ w.tip_base
    model_tip = m.fk(w.model, w.alpha_model)
    held = w.held()
    robot = RobotTruth(
        motor_stamp_ns=w.motor_stamp_ns, motor_seq=w.motor_seq,
        alpha_model_rad=[float(a) for a in w.alpha_model], alpha_true_rad=[float(a) for a in w.alpha_true],
        tip_pose_base=g.flat(w.tip_base), tip_pose_world=g.flat(tip_w),
        camera_pose_world=g.flat(tip_w @ w.model.camera),
        model_tip_error_mm=float(np.linalg.norm(w.tip_base[:3, 3] - model_tip[:3, 3])),
    )
    return WorldState(
        stamp_ns=stamp_ns, seq=seq, robot=robot,
        base=BaseTruth(station=w.stage.name, pose_world=g.flat(base),
                       offset_mm=[float(v) for v in w.stage.offset()], moving=w.stage.moving),
        tool=ToolTruth(pump_on=w.pump_on, vent_open=w.vent_open, pressure_kpa=float(w.pressure),
                       sealed=w.sealed, holding=None if held is None else held.id,
                       force_n=float(np.clip(w.force, -1000.0, 1000.0)), contact=w.contact),
        swabs=[swab_truth(s) for s in w.swabs],
        markers=[MarkerPose(id=mk.id, object=mk.object, size_mm=mk.size_mm, pose_world=g.flat(mk.pose))
                 for mk in w.st.markers],
        collisions=w.collisions, last_collision=w.last_collision, events=list(w.events),
    )


def swab_truth(s: Swab) -> SwabTruth:
    return SwabTruth(
        id=s.id, status=s.status, pose_world=g.flat(s.pose), length_mm=s.length, broken=s.broken,
        head=s.head, tube=s.head.tube if s.head is not None else s.tube, insertion_mm=s.insertion,
        bend_deg=s.bend_deg, sampled=s.sampled, sample_contact_s=min(s.contact_s, 86_400.0),
        peak_force_n=float(min(s.peak_force, 1000.0)),
    )
