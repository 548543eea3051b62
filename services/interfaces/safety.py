"""Safety messages every actuator listens to: the e-stop, the commanding client's heartbeat, the operator's clear."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from services.common.messages import Message, Mm, Name, PressureKpa, Reply, Request, Seq, ShortText, StampNs


class Heartbeat(Message, kw_only=True):
    """`<prefix>/safety/heartbeat`: the commanding client `client` is alive and in charge.

    Every actuator (motors, stage, suction) runs a deadman on it: a moving actuator stops by itself when
    its commanding client has been silent for its configured `deadman_s` (default 0.1 s), independent of
    the Zenoh liveliness lease. Clients beat at a fixed period well under that (the task runner: 20 ms).
    """

    client: Name


class EStop(Message, kw_only=True):
    """`<prefix>/safety/estop`. ANY sample on the key stops every actuator, even one that does not decode."""

    source: Name
    reason: ShortText = ""


# A clear is a person's decision; its reason is a sentence for the log and the events, never a document.
ClearReason = Annotated[str, msgspec.Meta(max_length=256)]
# A request larger than this is refused `too_large` without being decoded (a ClearLatch is ~150 bytes).
MAX_CLEAR_BYTES = 2_048
# Every actuator that serves `safety/clear` (its reply's `device`).
ClearDevice = Literal["motors", "platform", "vision"]
VelocityMmS = Annotated[float, msgspec.Meta(ge=-1_000.0, le=1_000.0)]


class ClearLatch(Request, kw_only=True):
    """`<prefix>/safety/clear` query: the operator clears every latched e-stop and fault.

    Its own key, apart from each device's command API, so that access control can allow it to the operator
    console alone (the task runner commands the devices but may not clear their latches). Every actuator
    (motors, platform, the tool head's suction) answers with one `ClearLatchReply`; a client collects the
    replies of all three (`QueryTarget.ALL`, consolidation `NONE`). A clear never moves anything: the motors
    and the stage return to held (`idle`, if this instance was enabled and the drives still are) or
    `disabled`; the suction keeps its pump and vent as they are. An e-stop received in the same control cycle
    as the clear wins (the device stays latched: `cleared` false).
    """

    client: Name  # who clears (the operator console: "operator"); logged and in the devices' events
    reason: ClearReason = ""
    # Only ask: each device answers with its latch (`latched_reason`) and whether a clear would be refused
    # now (`ok` false, `message` why: the e-stop still asserted, a persisting fault); nothing is cleared.
    dry_run: bool = False


class ClearLatchReply(Reply, kw_only=True):
    """One device's answer to a `ClearLatch`, sent after its control loop applied it, with what it measured then.

    `ok`: the device is not latched now and its state was measured. `cleared`: it was latched before and is
    not now. `status`: the device's status after (motors and stage: their `MotorStatus`/`BaseStatus`
    values; the suction: `ok`, `estop` or `sensor_fault`), `latched_reason`: the latch before (None: there
    was none), `message`: why not `ok` (a persisting fault, the stage still moving, an e-stop in the same
    cycle, no reading from the tool-head board), or what was done.

    The measured state: `measured_ns` (when it was measured, service clock), `state_seq` (the state
    sample that carries the same measurement, on motors/state or base/state), `moving`, `enabled`
    (motors, stage), `position_mm` (motors: the eight cable lengths; stage: its offset from `station`
    along the robot base axes), `velocity_mm_s` (same axes), and for the suction `pump_on`, `vent_open`,
    `pressure_kpa` (gauge), `sealed`.
    """

    device: ClearDevice
    ok: bool
    cleared: bool
    status: Name
    latched_reason: ShortText | None = None
    message: ShortText = ""
    measured_ns: StampNs | None = None
    state_seq: Seq | None = None
    moving: bool = False
    enabled: bool | None = None
    station: Name | None = None
    position_mm: Annotated[list[Mm], msgspec.Meta(max_length=8)] | None = None
    velocity_mm_s: Annotated[list[VelocityMmS], msgspec.Meta(max_length=8)] | None = None
    pump_on: bool | None = None
    vent_open: bool | None = None
    pressure_kpa: PressureKpa | None = None
    sealed: bool | None = None
