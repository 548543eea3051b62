"""A run the previous runner left interrupted (kill -9, power loss, a stop mid-run): was the swab in the mouth?

A restarted runner knows only the ledger. If the interrupted run's last step could have had the swab in the
patient's mouth it starts in fault with "swab may be in the mouth" set, refuses `start` naming that run,
and offers two ways out: `retreat` (when the mouth's geometry was recorded in go_to_patient, the measured
stage offset says how deep the swab is and the withdrawal runs as usual) or the operator's explicit
confirmation that the swab is out (`clear_swab`). Either is recorded in the ledger row.
"""

from __future__ import annotations

import json
import logging
from typing import TYPE_CHECKING

import numpy as np

from .context import Mouth, RunContext
from .ledger import Ledger, Run
from .supervisor import Cause

if TYPE_CHECKING:
    from .runner import Runner

log = logging.getLogger(__name__)

# Steps after which the swab may be in the mouth (go_to_patient ends at the approach point, in front of it,
# but an interrupted one may have been anywhere on its way).
RISKY = frozenset({"go_to_patient", "sample", "retract", "withdrawing", "aborting"})


def mouth_json(m: Mouth) -> str:
    return json.dumps({"station": m.station, "axis": [float(v) for v in m.axis],
                       "approach_offset": [float(v) for v in m.approach_offset], "approach_mm": m.approach_mm})


def mouth_from_json(text: str | None) -> Mouth | None:
    """The recorded mouth, or None when none was recorded (or the record is unreadable)."""
    if not text:
        return None
    try:
        d = json.loads(text)
        axis, off = np.asarray(d["axis"], dtype=float), np.asarray(d["approach_offset"], dtype=float)
        if axis.shape != (3,) or off.shape != (3,) or not np.all(np.isfinite(axis)) or not np.all(np.isfinite(off)):
            return None
        return Mouth(station=str(d["station"]), axis=axis, approach_offset=off, approach_mm=float(d["approach_mm"]))
    except (ValueError, KeyError, TypeError):
        return None


def held_run(ledger: Ledger) -> Run | None:
    """The newest run, if it was interrupted (or faulted) at a step that could leave the swab in the mouth,
    and its swab was not known out since."""
    row = ledger.newest()
    # A fault row counts too: a runner killed while it held the swab in the mouth (waiting for `retreat`,
    # or withdrawing) left it `fault` at that step; a withdrawal or a re-arm marks the swab out.
    if row is None or row.outcome not in ("interrupted", "fault") or row.step not in RISKY \
            or row.swab_out_ns is not None:
        return None
    return row


def describe(row: Run) -> str:
    patient = f", patient {row.patient_ref}" if row.patient_ref else ""
    return f"run {row.run_id} (sample {row.sample_id}{patient}) was interrupted during {row.step}"


def hold(rn: Runner) -> None:
    """At start-up: if the newest run is held (see `held_run`), the runner starts in fault with its context."""
    row = held_run(rn.ledger)
    if row is None:
        return
    what = describe(row)
    mouth = mouth_from_json(row.mouth)
    rn.ctx = RunContext(rn.services, run_id=row.run_id, sample_id=row.sample_id, patient_ref=row.patient_ref,
                        mouth=mouth, entered=mouth is not None, interrupted=what)
    why = f"{what}: the swab may be in the patient's mouth"
    rn.cause, rn.last_error = Cause("interrupted", why), why
    log.warning("%s", why)
    rn.fire("fault", why)
