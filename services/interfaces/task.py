"""Commands, replies, state and events of the task runner."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

import msgspec

from services.common.messages import Fraction, Message, Name, Reply, Request, Seconds, ShortText

SampleId = Annotated[str, msgspec.Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:\-]+$")]
# The patient's pseudonym (services/common/pseudonym.py): all the bus and the recordings ever carry of a patient.
PatientRef = Annotated[str, msgspec.Meta(min_length=18, max_length=18, pattern=r"^p-[0-9a-f]{16}$")]
# What a recording keeps of a start's patient id (see redact_command); a valid SampleId, so a replay starts.
REDACTED = "redacted"


class TaskStateName(StrEnum):
    IDLE = "idle"
    PREFLIGHT = "preflight"
    PICK_SWAB = "pick_swab"
    GO_TO_PATIENT = "go_to_patient"
    SAMPLE = "sample"
    RETRACT = "retract"
    INTO_TUBE = "into_tube"
    BREAK_OFF = "break_off"
    RELEASE = "release"
    HOME = "home"
    DONE = "done"
    ABORTING = "aborting"
    FAULT = "fault"
    WITHDRAWING = "withdrawing"  # from fault: the slow withdrawal of the swab out of the mouth


# --- commands: one queryable, a tagged union on "cmd" --------------------------------------------
class _Cmd(Request, tag_field="cmd", kw_only=True):
    pass


class Start(_Cmd, tag="start", kw_only=True):
    """Start a run. `patient_id` goes into the ledger only; the runner replies with its pseudonym
    (`state.patient_ref`), which is what task/state and the logs carry (docs/privacy.md)."""

    procedure: Name = "nucleic-acid"
    sample_id: SampleId
    patient_id: SampleId
    # A sample id the ledger already has is refused (a relabelled or repeated tube) unless the operator says so.
    force: bool = False


class Pause(_Cmd, tag="pause", kw_only=True):
    pass


class Resume(_Cmd, tag="resume", kw_only=True):
    pass


class Abort(_Cmd, tag="abort", kw_only=True):
    reason: ShortText = "operator abort"


class Confirm(_Cmd, tag="confirm", kw_only=True):
    pass


class Status(_Cmd, tag="status", kw_only=True):
    pass


class Rearm(_Cmd, tag="rearm", kw_only=True):
    """Operator acknowledges a fault: the runner goes back to idle (motors stay as the operator left them).

    Accepted only in `fault` with the swab out of the mouth."""


class Retreat(_Cmd, tag="retreat", kw_only=True):
    """Withdraw the swab slowly out of the mouth along the measured insertion axis, to the approach point.

    Accepted only in `fault`, with the swab (possibly) in the mouth and the arm and stage cleared (not
    faulted, no e-stop latched): the operator's way out after an e-stop or a device fault."""


SlotIndex = Annotated[int, msgspec.Meta(ge=0, le=63)]


class Refill(_Cmd, tag="refill", kw_only=True):
    """The operator reloaded the station: the given holder slots are full and the given tubes free again
    (None: all of them). Accepted only outside a run (idle, done, fault)."""

    slots: Annotated[list[SlotIndex], msgspec.Meta(max_length=64)] | None = None
    tubes: Annotated[list[Name], msgspec.Meta(max_length=64)] | None = None


class ClearSwab(_Cmd, tag="clear_swab", kw_only=True):
    """The operator confirms the swab is out of the patient's mouth, after a restart of the runner left an
    interrupted run whose swab may be inside. Accepted only then; recorded in the ledger with the text."""

    confirmation: Annotated[str, msgspec.Meta(min_length=3, max_length=256)]


TaskCommand = Start | Pause | Resume | Abort | Confirm | Status | Rearm | Retreat | Refill | ClearSwab


class TaskState(Message, kw_only=True):
    """`<prefix>/task/state`: on every change and at 2 Hz."""

    state: TaskStateName
    step: Annotated[int, msgspec.Meta(ge=0, le=100)]
    n_steps: Annotated[int, msgspec.Meta(ge=1, le=100)]
    progress: Fraction
    run_id: str | None = None
    sample_id: str | None = None
    patient_ref: PatientRef | None = None  # the run's patient, pseudonymous (never the id)
    elapsed_s: Seconds = 0.0
    paused: bool = False
    waiting_confirm: bool = False
    phase: ShortText = ""
    last_error: ShortText | None = None
    # The swab may be inside the patient's mouth (measured insertion past the entry, or not known to be out).
    swab_in_mouth: bool = False
    slots_full: Annotated[list[SlotIndex], msgspec.Meta(max_length=64)] = msgspec.field(default_factory=list)
    tubes_free: Annotated[list[Name], msgspec.Meta(max_length=64)] = msgspec.field(default_factory=list)


class TaskReply(Reply, kw_only=True):
    accepted: bool
    reason: ShortText = ""
    state: TaskState


class TaskEventKind(StrEnum):
    TRANSITION = "transition"
    COMMAND = "command"  # an outgoing command of the runner and the reply it got
    NOTE = "note"


class TaskEvent(Message, kw_only=True):
    """`<prefix>/task/events`: every transition with its reason, and every command the runner sends."""

    kind: TaskEventKind
    run_id: str | None = None
    source: TaskStateName | None = None
    dest: TaskStateName | None = None
    trigger: ShortText = ""
    reason: ShortText = ""
    key: ShortText = ""
    request: Annotated[str, msgspec.Meta(max_length=1_000_000)] = ""
    reply: Annotated[str, msgspec.Meta(max_length=1_000_000)] = ""


def redact_command(payload: bytes) -> bytes:
    """A `task/cmd` payload as recordings and events may keep it: any `patient_id` replaced by REDACTED.

    Works on the JSON object, not the typed command, so a malformed start (an unknown field) is redacted
    too; a payload that is not a JSON object is not a command and is kept as it is."""
    # Every other command, cheaply (the recorder calls this on every query); an escaped key ("patient\u005fid")
    # decodes to the same field, so any escape takes the full path.
    if b"patient_id" not in payload and b"\\u" not in payload:
        return payload
    try:
        obj = msgspec.json.decode(payload)
    except msgspec.DecodeError:
        return payload
    if not isinstance(obj, dict) or "patient_id" not in obj:
        return payload
    obj["patient_id"] = REDACTED
    return msgspec.json.encode(obj)
