"""`swab ledger forget RUN_ID... --yes`: delete a run's personal data: its recording and its ledger row's patient.

The row itself stays (the sample's record: sample id, tube, outcome, what happened), with its patient id
and ref cleared and `forgotten_ns` set; the run's directory (session.mcap, monitor.rrd, ledger.json,
logs/, as `make demo` writes it) is deleted. A recording several runs share goes only with all of them.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from .interrupted import held_run
from .ledger import Ledger

# What a run's own directory holds (services/demo.py); a directory with anything else is not deleted whole.
RUN_FILES = frozenset({"session.mcap", "monitor.rrd", "ledger.json", "logs"})
ROOT = Path(__file__).resolve().parents[2]


class ForgetError(Exception):
    """Why nothing was deleted."""


@dataclass
class Plan:
    run_ids: list[str]
    dirs: dict[Path, list[str]] = field(default_factory=dict)  # run directories (and what they hold), deleted whole
    files: list[Path] = field(default_factory=list)  # recordings outside a run directory of their own
    notes: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"clear the patient of run {r} in the ledger" for r in self.run_ids]
        out += [f"delete the run directory {d}/ ({', '.join(held)})" for d, held in self.dirs.items()]
        out += [f"delete the recording {f}" for f in self.files]
        return out + self.notes


def _locate(recording: str) -> Path | None:
    """The recording as the runner named it: relative to here (like --db), else to the project root (the
    services' working directory)."""
    p = Path(recording)
    for cand in (p, ROOT / p) if not p.is_absolute() else (p,):
        if cand.exists():
            return cand.resolve()
    return None


def plan(ledger: Ledger, run_ids: list[str]) -> Plan:
    """What forgetting `run_ids` deletes; ForgetError when a run is unknown, active, or holds the swab."""
    out = Plan(list(dict.fromkeys(run_ids)))
    held = held_run(ledger)
    recordings: set[str] = set()
    for rid in out.run_ids:
        row = ledger.get(rid)
        if row is None:
            raise ForgetError(f"no run {rid!r} in the ledger {ledger.path} (`swab ledger` lists the runs)")
        if row.outcome == "running":
            raise ForgetError(f"run {rid} is active: abort it or let it end first")
        if held is not None and held.run_id == rid:
            raise ForgetError(f"run {rid} was interrupted with the swab possibly in the mouth: `swab retreat` or "
                              "`swab swab-out --confirm TEXT` first")
        if row.forgotten_ns is not None:
            out.notes.append(f"run {rid} was forgotten before")
        if row.recording_path:
            recordings.add(row.recording_path)
    ledger_dir = ledger.path.resolve().parent
    for rec in sorted(recordings):
        others = [r for r in ledger.sharing(rec) if r not in out.run_ids]
        if others:
            raise ForgetError(f"the recording {rec} also holds runs {', '.join(others)}: forget them together "
                              f"(`swab ledger forget {' '.join([*out.run_ids, *others])} --yes`)")
        path = _locate(rec)
        if path is None:
            out.notes.append(f"the recording {rec} is not there (deleted before?)")
            continue
        d = path.parent
        held_files = sorted(p.name for p in d.iterdir())
        if set(held_files) <= RUN_FILES and d not in (ledger_dir, ROOT, Path.cwd().resolve()):
            out.dirs[d] = held_files
        else:
            out.files.append(path)
            out.notes.append(f"{d}/ holds other files: only the recording is deleted")
    return out


def apply(ledger: Ledger, p: Plan, now_ns: int) -> bool:
    """Delete first, then clear the rows: a deletion that fails leaves the row as it was, to try again.
    Returns whether the ledger's files no longer hold the old values (see Ledger.forget)."""
    for d in p.dirs:
        shutil.rmtree(d)
    for f in p.files:
        f.unlink(missing_ok=True)
    return all([ledger.forget(rid, now_ns) for rid in p.run_ids])
