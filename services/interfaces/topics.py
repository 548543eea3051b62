"""The topic registry: every key of the system, written once, with its type, kind, delivery and rate.

The bus (delivery policies), the recorder (channels and JSON Schemas), the monitor (dispatch), the task
runner (inputs), the lockstep replay and docs/ARCHITECTURE.md (the key table, checked by a test) all
derive from `TOPICS`. To add a topic: add its message type to the domain module of this package, add one
`Topic(...)` line below, and a `Keys` property if code spells it (tests check the two agree).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from . import kinematics as kin
from . import monitor as mon
from . import motors as mot
from . import platform as plat
from . import record, safety, sim, sim_stage
from . import task as tsk
from . import toolhead as th


class Kind(StrEnum):
    SAMPLE = "sample"  # published samples
    QUERY = "query"  # a queryable: request type -> reply type
    TOKEN = "liveliness"  # liveliness tokens


class Delivery(StrEnum):
    # Must not be lost under load (decisions and recordings depend on them): publishers block.
    BLOCK = "block"
    # High-rate streams: a stale sample is worth less than a stalled loop; the next is a cycle away.
    DROP = "drop"
    # Safety traffic: real-time priority, express (unbatched); blocks (e-stop) or drops (heartbeat).
    URGENT_BLOCK = "urgent_block"
    URGENT_DROP = "urgent_drop"


@dataclass(frozen=True)
class Topic:
    suffix: str  # the key after `<prefix>/`; `*` stands for one chunk (a service name)
    type: Any  # the msgspec type of the samples (SAMPLE) or of the request body (QUERY); None: binary/token
    kind: Kind
    publisher: str  # who publishes the samples or serves the queryable
    consumers: tuple[str, ...]
    reply: Any = None  # QUERY: the reply type (failures are services.common.messages.ErrorReply)
    delivery: Delivery = Delivery.BLOCK
    rate_hz: float | None = None  # nominal rate of a stream; None: on change / on demand
    encoding: str = "json"  # message encoding; binary topics name theirs (e.g. jpeg)
    header: Any = None  # the type carried in the Zenoh attachment (binary topics)
    doc: str = ""

    def key(self, prefix: str) -> str:
        return f"{prefix}/{self.suffix}"

    @property
    def type_name(self) -> str:
        """The stable schema name of the type: `cruciswab.<domain>.<Type>` (module paths may move)."""
        return schema_name(self.type) if self.type is not None else ""


def schema_name(typ: Any) -> str:
    """`cruciswab.<domain>.<Name>`: stable across code moves, unlike a module path."""
    try:
        return _NAMES[id(typ)]
    except KeyError:
        raise ValueError(f"{typ!r} is not a message type of services.interfaces") from None


# Every exported message type (classes and tagged unions alike) by identity -> its schema name.
_NAMES: dict[int, str] = {
    id(v): f"cruciswab.{mod.__name__.rsplit('.', 1)[-1]}.{k}"
    for mod in (safety, kin, mot, plat, th, sim, sim_stage, tsk, mon, record)
    for k, v in vars(mod).items()
    if not k.startswith("_") and getattr(v, "__module__", None) in (mod.__name__, "types", "typing")
}


S, Q, T = Kind.SAMPLE, Kind.QUERY, Kind.TOKEN
B, D, UB, UD = Delivery.BLOCK, Delivery.DROP, Delivery.URGENT_BLOCK, Delivery.URGENT_DROP
EVERYONE = ("task", "monitor", "recorder")

TOPICS: tuple[Topic, ...] = (
    Topic("alive/*", None, T, "every service", ("stack", "task", "motors", "platform", "vision", "recorder"),
          doc="liveliness token, declared once the service is ready; the task runner's is the commanding client's"),
    # safety
    Topic("safety/estop", safety.EStop, S, "anyone", ("motors", "platform", "vision", "task"), delivery=UB,
          doc="any sample latches every actuator, even one that does not decode"),
    Topic("safety/heartbeat", safety.Heartbeat, S, "task", ("motors", "platform", "vision"), delivery=UD,
          rate_hz=50.0, doc="the commanding client is alive; every actuator's deadman"),
    Topic("safety/clear", safety.ClearLatch, Q, "motors,platform,vision", ("operator",),
          reply=safety.ClearLatchReply,
          doc="the operator's clear of every latched e-stop/fault; each actuator replies with its measured state"),
    # kinematics
    Topic("kinematics/fk", kin.FkRequest, Q, "kinematics", ("task", "demo"), reply=kin.FkReply),
    Topic("kinematics/ik", kin.IkRequest, Q, "kinematics", ("demo",), reply=kin.IkReply),
    Topic("kinematics/plan", kin.PlanRequest, Q, "kinematics", ("task", "demo"), reply=kin.PlanReply),
    Topic("kinematics/state", kin.KinematicsState, S, "kinematics", ("vision", "task", "monitor"), delivery=D,
          rate_hz=100.0, doc="the robot's estimated state, one per motor state (same stamp): 100 Hz moving, "
              "10 Hz at rest"),
    # motors
    Topic("motors/cmd", mot.MotorCommand, Q, "motors", ("task", "bench"), reply=mot.MotorReply,
          doc="replies after the control cycle that applied the command, with that cycle's measurement"),
    Topic("motors/state", mot.MotorState, S, "motors", ("kinematics", "sim", "task", "monitor"), delivery=D,
          rate_hz=100.0, doc="every control cycle's (100 Hz) while moving, homing or changing; 10 Hz at rest"),
    Topic("motors/events", mot.MotorEvent, S, "motors", ("task", "monitor")),
    # base stage
    Topic("base/cmd", plat.BaseRequest, Q, "platform", ("task",), reply=plat.BaseReply,
          doc="enable/disable/goto/move/path/servo/stop/status; stops answered at rest"),
    Topic("base/state", plat.BaseState, S, "platform", ("task", "monitor"), delivery=D, rate_hz=50.0,
          doc="every control cycle's (50 Hz) while moving, stopping or changing; 10 Hz at rest"),
    Topic("base/events", plat.BaseEvent, S, "platform", ("task",)),
    Topic("base/servo", plat.BaseServo, S, "task", ("platform",), delivery=D, rate_hz=50.0,
          doc="setpoints of a running servo motion (the force-regulated sampling), latest wins; no setpoint "
              "for servo_timeout_s stops the stage"),
    # tool head
    Topic("tool/detections", th.Detections, S, "vision", ("task",), rate_hz=30.0,
          doc="every processed frame's, made only while subscribed (the task runner, while a step locates)"),
    Topic("tool/detections/view", th.Detections, S, "vision", ("monitor",), delivery=D, rate_hz=5.0,
          doc="the viewers' copy: the same messages at most [vision] view_hz, made only while subscribed; "
              "never a safety or control input"),
    Topic("tool/track", th.Track, S, "vision", ("task", "monitor"), rate_hz=30.0,
          doc="each tracked object's filtered pose predicted to the publish time, one per object per processed "
              "frame, made only while subscribed and [vision.tracking] enabled (the monitor subscribes only "
              "while the task samples)"),
    Topic("tool/camera/frame", None, S, "vision", ("monitor", "recorder"), delivery=D, rate_hz=30.0,
          encoding="jpeg", header=th.FrameHeader, doc="JPEG payload, FrameHeader JSON in the attachment"),
    Topic("tool/suction/cmd", th.SuctionCommand, Q, "vision", ("task",), reply=th.SuctionReply),
    Topic("tool/suction/state", th.SuctionState, S, "vision", ("task", "monitor")),
    Topic("tool/force", th.ForceReading, S, "vision", ("task", "monitor")),
    Topic("tool/status", th.ToolStatus, S, "vision", ("task", "monitor")),
    # simulator (sim profile only)
    Topic("sim/world", sim.WorldState, S, "sim", ("vision", "monitor"), delivery=D,
          doc="ground truth: simulated backends and tests only, never decisions"),
    Topic("sim/tool/cmd", sim.PneumaticsRequest, Q, "sim", ("vision",), reply=sim.PneumaticsReply),
    Topic("sim/stage/cmd", sim_stage.SimStageRequest, Q, "sim", ("platform",), reply=sim_stage.SimStageReply,
          doc="the simulated stage controller's link, polled every cycle by the platform's sim backend (50 Hz "
              "moving, 10 Hz at rest)"),
    # task
    Topic("task/cmd", tsk.TaskCommand, Q, "task", ("operator",), reply=tsk.TaskReply,
          doc="start/pause/resume/abort/confirm/status/rearm/retreat/refill, each only in the state that expects it"),
    Topic("task/state", tsk.TaskState, S, "task", ("operator", "monitor", "stack")),
    Topic("task/events", tsk.TaskEvent, S, "task", ("monitor", "recorder", "lockstep replay"),
          doc="every transition with its reason, every command sent and its reply"),
    # tools
    Topic("monitor/stats", None, Q, "monitor", ("tests",), reply=mon.MonitorStats),
    Topic("record/status", None, Q, "recorder", ("demo", "tests"), reply=record.RecordStatus,
          doc="parameters `received=N;timeout=S`: answered once N messages are written"),
)

BY_SUFFIX: dict[str, Topic] = {t.suffix: t for t in TOPICS}


def lookup(suffix: str) -> Topic | None:
    """The topic of a concrete key suffix (`alive/motors` matches `alive/*`)."""
    t = BY_SUFFIX.get(suffix)
    if t is not None:
        return t
    head, _, tail = suffix.rpartition("/")
    if head and "/" not in tail:
        return BY_SUFFIX.get(f"{head}/*")
    return None


def by_type_name(name: str) -> Any:
    """The type whose schema name is `name` (request, reply, sample or header types), or None."""
    return _TYPES_BY_NAME.get(name)


_TYPES_BY_NAME: dict[str, Any] = {
    schema_name(typ): typ
    for t in TOPICS for typ in (t.type, t.reply, t.header) if typ is not None
}


def markdown_table() -> str:
    """The key table of docs/ARCHITECTURE.md (a test checks the doc holds exactly this)."""
    rows = ["| key | kind | type (reply) | delivery, rate | publisher / queryable | consumers |",
            "|---|---|---|---|---|---|"]
    for t in TOPICS:
        typ = "liveliness token" if t.kind is Kind.TOKEN else (
            t.type_name.removeprefix("cruciswab.") if t.type is not None else f"{t.encoding} bytes")
        if t.reply is not None:
            typ += f" -> {schema_name(t.reply).removeprefix('cruciswab.')}"
        if t.header is not None:
            typ += f" (attachment {schema_name(t.header).removeprefix('cruciswab.')})"
        rate = "" if t.kind is not Kind.SAMPLE else f"{t.delivery.value}" + (f", {t.rate_hz:g} Hz" if t.rate_hz else "")
        doc = f" — {t.doc}" if t.doc else ""
        rows.append(f"| `<prefix>/{t.suffix}` | {t.kind.value} | `{typ}`{doc} | {rate} | {t.publisher} | "
                    f"{', '.join(t.consumers)} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    import sys

    sys.stdout.write(markdown_table())
