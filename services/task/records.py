"""The record of the current run: its ledger row (written before each transition is announced) and what it
took from the station's inventory."""

from __future__ import annotations

from services.interfaces.task import Start
from services.interfaces.task import TaskStateName as S

from .inventory import Inventory
from .ledger import Ledger
from .machine import STEPPING


class Records:
    def __init__(self, ledger: Ledger, inventory: Inventory, recording_path: str | None) -> None:
        self.ledger, self.inventory, self.recording_path = ledger, inventory, recording_path

    def begin(self, run_id: str, cmd: Start, patient_ref: str, slot: int, now_ns: int) -> None:
        # The one place the patient's id is written: the ledger row, next to its ref.
        self.ledger.start(run_id, cmd.sample_id, cmd.patient_id, cmd.procedure, now_ns, self.recording_path,
                          slot=slot, patient_ref=patient_ref)

    def transition(self, run_id: str | None, st: S, prev: S, reason: str, error: str | None, now_ns: int) -> None:
        if run_id is None:
            return
        if st in STEPPING:
            self.ledger.step(run_id, st.value, now_ns)
        elif st == S.DONE:
            self.ledger.finish(run_id, "success", now_ns)
        elif st == S.FAULT and prev in (S.WITHDRAWING, S.IDLE, S.DONE):
            # After a withdrawal, or a fault outside a run (a restart's interrupted run): the row keeps its
            # outcome, the reason is added.
            self.ledger.annotate(run_id, reason, now_ns)
        elif st == S.FAULT:
            self.ledger.finish(run_id, "fault", now_ns, error)
        elif st == S.IDLE and prev == S.ABORTING:
            self.ledger.finish(run_id, "aborted", now_ns, error)

    def used_slot(self, run_id: str | None, slot: int, state: str, now_ns: int) -> None:
        if run_id is not None:
            self.inventory.use_slot(slot, run_id, now_ns, state)

    def used_tube(self, run_id: str | None, tube: str, step: S, now_ns: int) -> None:
        if run_id is not None:
            self.inventory.use_tube(tube, run_id, now_ns)
            self.ledger.step(run_id, step.value, now_ns, tube)

    def annotate(self, run_id: str | None, text: str, now_ns: int) -> None:
        if run_id is not None:
            self.ledger.annotate(run_id, text, now_ns)

    def interrupted(self, run_id: str | None, step: S, why: str, now_ns: int) -> None:
        """A clean stop mid-run leaves its row `interrupted`, never `running`."""
        if run_id is not None and step in STEPPING:
            self.ledger.finish(run_id, "interrupted", now_ns, f"{why} during {step.value}")

    def mouth(self, run_id: str | None, mouth_json: str, now_ns: int) -> None:
        if run_id is not None:
            self.ledger.set_mouth(run_id, mouth_json, now_ns)

    def swab_out(self, run_id: str | None, text: str, now_ns: int) -> None:
        if run_id is not None:
            self.ledger.swab_out(run_id, text, now_ns)

    def mark_out(self, run_id: str | None, now_ns: int) -> None:
        if run_id is not None:
            self.ledger.mark_out(run_id, now_ns)
