"""The sample ledger: one SQLite (WAL) row per run, updated at every step so a crash leaves the truth.

It is the only place that keeps a patient's id (next to its pseudonym `patient_ref`); `forget` clears both
and keeps the rest of the row, the sample's record (docs/privacy.md)."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY,
    sample_id TEXT NOT NULL,
    patient_id TEXT NOT NULL,
    tube_id TEXT,
    procedure TEXT NOT NULL,
    start_ns INTEGER NOT NULL,
    end_ns INTEGER,
    step TEXT NOT NULL,
    outcome TEXT NOT NULL DEFAULT 'running',
    failure_reason TEXT,
    recording_path TEXT,
    updated_ns INTEGER NOT NULL,
    slot INTEGER,
    mouth TEXT,
    swab_out_ns INTEGER,
    patient_ref TEXT,
    forgotten_ns INTEGER
);
"""
# Columns added after the first ledgers were written: (name, type), added when missing.
ADDED = (("slot", "INTEGER"), ("mouth", "TEXT"), ("swab_out_ns", "INTEGER"), ("patient_ref", "TEXT"),
         ("forgotten_ns", "INTEGER"))

COLUMNS = ("run_id", "sample_id", "patient_id", "tube_id", "procedure", "start_ns", "end_ns", "step",
           "outcome", "failure_reason", "recording_path", "updated_ns", "slot", "mouth", "swab_out_ns", "patient_ref",
           "forgotten_ns")


@dataclass(frozen=True)
class Run:
    run_id: str
    sample_id: str
    patient_id: str
    tube_id: str | None
    procedure: str
    start_ns: int
    end_ns: int | None
    step: str
    outcome: str
    failure_reason: str | None
    recording_path: str | None
    updated_ns: int
    slot: int | None = None
    mouth: str | None = None  # JSON: the mouth as located in go_to_patient (station, axis, approach)
    swab_out_ns: int | None = None  # when the swab was known out again after an interruption
    patient_ref: str | None = None  # the patient's pseudonym (None: forgotten, or a row older than refs)
    forgotten_ns: int | None = None  # when `swab ledger forget` cleared the patient and deleted the recording


class Ledger:
    """Each write is its own committed transaction; WAL keeps readers (`swab ledger`) off the writer."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            # Cleared values (`forget`) are overwritten with zeros in the file, not left in free space.
            self._db.execute("PRAGMA secure_delete=ON")
            self._db.executescript(SCHEMA)
            cols = {r[1] for r in self._db.execute("PRAGMA table_info(runs)")}
            for name, typ in ADDED:
                if name not in cols:  # a ledger written before the column existed
                    self._db.execute(f"ALTER TABLE runs ADD COLUMN {name} {typ}")
        except sqlite3.DatabaseError as exc:
            raise ValueError(f"ledger {self.path} is not a usable SQLite database: {exc}") from exc

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One atomic transaction on the ledger's database (the inventory shares it)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def start(self, run_id: str, sample_id: str, patient_id: str, procedure: str, now_ns: int,
              recording_path: str | None = None, tube_id: str | None = None, slot: int | None = None,
              patient_ref: str | None = None) -> None:
        with self._lock:
            self._db.execute(
                "INSERT INTO runs (run_id, sample_id, patient_id, procedure, start_ns, step, recording_path,"
                " updated_ns, tube_id, slot, patient_ref) VALUES (?, ?, ?, ?, ?, 'preflight', ?, ?, ?, ?, ?)",
                (run_id, sample_id, patient_id, procedure, now_ns, recording_path, now_ns, tube_id, slot,
                 patient_ref),
            )

    def fill_refs(self, ref: Callable[[str], str]) -> int:
        """Give rows written before pseudonyms existed their patient's ref; returns how many."""
        with self._lock:
            rows = self._db.execute("SELECT run_id, patient_id FROM runs WHERE patient_ref IS NULL"
                                    " AND patient_id != '' AND forgotten_ns IS NULL").fetchall()
            for run_id, pid in rows:
                self._db.execute("UPDATE runs SET patient_ref = ? WHERE run_id = ?", (ref(pid), run_id))
        return len(rows)

    def forget(self, run_id: str, now_ns: int) -> bool:
        """Clear the row's patient (id and ref) and mark it forgotten; the sample's record stays. Returns
        whether the old values are gone from the files too (the WAL holds old pages until it is truncated,
        which waits for no reader to be in a transaction)."""
        with self._lock:
            self._db.execute("UPDATE runs SET patient_id = '', patient_ref = NULL, forgotten_ns = ?, updated_ns = ?"
                             " WHERE run_id = ?", (now_ns, now_ns, run_id))
            busy, _, _ = self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        return not busy

    def sharing(self, recording_path: str) -> list[str]:
        """The runs (not forgotten) whose ledger rows name this recording."""
        with self._lock:
            return [r[0] for r in self._db.execute(
                "SELECT run_id FROM runs WHERE recording_path = ? AND forgotten_ns IS NULL ORDER BY start_ns",
                (recording_path,))]

    def step(self, run_id: str, step: str, now_ns: int, tube_id: str | None = None) -> None:
        with self._lock:
            self._db.execute(
                "UPDATE runs SET step = ?, tube_id = COALESCE(?, tube_id), updated_ns = ? WHERE run_id = ?",
                (step, tube_id, now_ns, run_id),
            )

    def finish(self, run_id: str, outcome: str, now_ns: int, failure_reason: str | None = None) -> None:
        with self._lock:
            self._db.execute(
                "UPDATE runs SET outcome = ?, failure_reason = ?, end_ns = ?, updated_ns = ? WHERE run_id = ?",
                (outcome, failure_reason, now_ns, now_ns, run_id),
            )

    def set_mouth(self, run_id: str, mouth_json: str, now_ns: int) -> None:
        with self._lock:
            self._db.execute("UPDATE runs SET mouth = ?, updated_ns = ? WHERE run_id = ?", (mouth_json, now_ns, run_id))

    def swab_out(self, run_id: str, text: str, now_ns: int) -> None:
        """The swab of an interrupted run is out again (withdrawn, or the operator confirmed it): recorded."""
        self.annotate(run_id, text, now_ns)
        self.mark_out(run_id, now_ns)

    def mark_out(self, run_id: str, now_ns: int) -> None:
        """The swab of this run is measured out of the mouth (withdrawn, or out at re-arm)."""
        with self._lock:
            self._db.execute("UPDATE runs SET swab_out_ns = ?, updated_ns = ? WHERE run_id = ?",
                             (now_ns, now_ns, run_id))

    def newest(self) -> Run | None:
        rows = self.runs(1)
        return rows[0] if rows else None

    def annotate(self, run_id: str, text: str, now_ns: int) -> None:
        """Append to a row's failure reason (what happened after the fault: stops, withdrawal)."""
        with self._lock:
            self._db.execute(
                "UPDATE runs SET failure_reason = CASE WHEN failure_reason IS NULL OR failure_reason = '' THEN ?"
                " ELSE failure_reason || '; ' || ? END, updated_ns = ? WHERE run_id = ?",
                (text, text, now_ns, run_id),
            )

    def interrupt_running(self, now_ns: int, found: str) -> list[str]:
        """Rows still `running` belong to a runner that died (kill -9, power loss): mark them `interrupted`
        with when that was found. Returns their run ids."""
        with self._lock:
            ids = [r[0] for r in self._db.execute("SELECT run_id FROM runs WHERE outcome = 'running'")]
            self._db.execute(
                "UPDATE runs SET outcome = 'interrupted', failure_reason = 'the task runner stopped during step '"
                " || step || ' (' || ? || ')', end_ns = ?, updated_ns = ? WHERE outcome = 'running'",
                (found, now_ns, now_ns),
            )
        return ids

    def runs(self, limit: int = 100) -> list[Run]:
        with self._lock:
            rows = self._db.execute(
                f"SELECT {', '.join(COLUMNS)} FROM runs ORDER BY start_ns DESC LIMIT ?", (limit,)
            ).fetchall()
        return [Run(*r) for r in rows]

    def get(self, run_id: str) -> Run | None:
        with self._lock:
            row = self._db.execute(f"SELECT {', '.join(COLUMNS)} FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        return Run(*row) if row else None

    def by_sample(self, sample_id: str) -> Run | None:
        """The newest run of this sample id, if any (a start with a used id is refused unless forced)."""
        with self._lock:
            row = self._db.execute(f"SELECT {', '.join(COLUMNS)} FROM runs WHERE sample_id = ? "
                                   "ORDER BY start_ns DESC LIMIT 1", (sample_id,)).fetchone()
        return Run(*row) if row else None

    def close(self) -> None:
        with self._lock:
            self._db.close()
