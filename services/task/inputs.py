"""Decoding of the runner's inputs into the World: which keys it listens to and what each updates."""

from __future__ import annotations

import logging
from collections import deque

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


def on_sample(world: World, tag: str, sample: zenoh.Sample) -> None:
    data = sample.payload.to_bytes()
    if tag == "estop":
        # Any sample on the e-stop key counts, even one that does not decode: fail safe.
        world.estop = data.decode(errors="replace")[:200] or "e-stop"
        return
    if tag == "motors_state":
        ms = decode(data, mm.MotorState)
        world.stamp(ms.stamp_ns)
        world.motors = ms
        world.motors_hist.append(ms)
    elif tag == "motors_events":
        ev = decode(data, mm.MotorEvent)
        world.stamp(ev.stamp_ns)
        world.motor_events.append(ev)
        del world.motor_events[:-MAX_EVENTS]
    elif tag == "kin_state":
        ks = decode(data, KinematicsState)
        world.stamp(ks.stamp_ns)
        world.kin = ks
        world.kin_hist.append(ks)
    else:
        if tag == "detections":
            det = decode(data, vm.Detections)
            world.stamp(det.stamp_ns)
            for d in det.detections:
                world.detections.setdefault(d.object_id, deque(maxlen=1024)).append((det, d))
        elif tag == "suction":
            su = decode(data, vm.SuctionState)
            world.stamp(su.stamp_ns)
            world.suction = su
            world.suction_hist.append(su)
        elif tag == "force":
            fo = decode(data, vm.ForceReading)
            world.stamp(fo.stamp_ns)
            world.force = fo
            world.force_hist.append(fo)
        elif tag == "tool_status":
            ts = decode(data, vm.ToolStatus)
            world.stamp(ts.stamp_ns)
            world.tool_status = ts
