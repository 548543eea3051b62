"""Decoding of the runner's inputs into the World: which keys it listens to and what each updates."""

from __future__ import annotations

import logging
from collections import deque
from typing import Any

import zenoh

from services.common.keys import Keys
from services.common.messages import decode
from services.kinematics.messages import KinematicsState
from services.motors import messages as mm
from services.vision import messages as vm

from .world import World

log = logging.getLogger(__name__)

MAX_EVENTS = 256


def SUBSCRIPTIONS(k: Keys) -> list[tuple[str, str]]:
    return [
        (k.motors_state, "motors_state"),
        (k.motors_events, "motors_events"),
        (k.kinematics_state, "kin_state"),
        (k.tool_detections, "detections"),
        (k.tool_suction_state, "suction"),
        (k.tool_force, "force"),
        (k.tool_status, "tool_status"),
        (k.safety_estop, "estop"),
    ]


def on_alive(world: World, sample: zenoh.Sample) -> None:
    name = str(sample.key_expr).rsplit("/", 1)[-1]
    if sample.kind == zenoh.SampleKind.PUT:
        world.alive.add(name)
    else:
        world.alive.discard(name)


# tag -> (message type, World attribute holding the latest, World history or None)
STREAMS: dict[str, tuple[type, str, str | None]] = {
    "motors_state": (mm.MotorState, "motors", "motors_hist"),
    "kin_state": (KinematicsState, "kin", "kin_hist"),
    "suction": (vm.SuctionState, "suction", "suction_hist"),
    "force": (vm.ForceReading, "force", "force_hist"),
    "tool_status": (vm.ToolStatus, "tool_status", None),
}


def on_sample(world: World, tag: str, sample: zenoh.Sample) -> None:
    data = sample.payload.to_bytes()
    if tag == "estop":
        # Any sample on the e-stop key counts, even one that does not decode: fail safe.
        world.estop = data.decode(errors="replace")[:200] or "e-stop"
        return
    if tag in STREAMS:
        typ, latest, hist = STREAMS[tag]
        msg: Any = decode(data, typ)
        world.stamp(msg.stamp_ns)
        setattr(world, latest, msg)
        if hist is not None:
            getattr(world, hist).append(msg)
    elif tag == "motors_events":
        ev = decode(data, mm.MotorEvent)
        world.stamp(ev.stamp_ns)
        world.motor_events.append(ev)
        del world.motor_events[:-MAX_EVENTS]
    elif tag == "detections":
        det = decode(data, vm.Detections)
        world.stamp(det.stamp_ns)
        for d in det.detections:
            world.detections.setdefault(d.object_id, deque(maxlen=1024)).append((det, d))
