"""The station's consumables: which swab holder slots are full and which tubes are free, kept in the ledger.

The inventory lives in the ledger's SQLite database, so it survives runs, restarts and crashes together
with the runs that used it. A run takes the lowest full slot and the first free tube (in the procedure's
order); the slot is used once its swab is picked (or given up after the grasp retries), the tube once the
swab went into it. `refill` (the operator reloaded the station) makes them full and free again.
"""

from __future__ import annotations

from dataclasses import dataclass

from .ledger import Ledger

SCHEMA = """
CREATE TABLE IF NOT EXISTS slots (slot INTEGER PRIMARY KEY, state TEXT NOT NULL, run_id TEXT,
                                  updated_ns INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS tubes (tube TEXT PRIMARY KEY, state TEXT NOT NULL, run_id TEXT,
                                  updated_ns INTEGER NOT NULL);
"""


@dataclass(frozen=True)
class Stock:
    slots_full: list[int]
    tubes_free: list[str]


class Inventory:
    def __init__(self, ledger: Ledger, n_slots: int, tubes: list[str]) -> None:
        self.ledger = ledger
        self.n_slots = n_slots
        self.tubes = list(tubes)
        with ledger.transaction() as db:
            for stmt in SCHEMA.strip().split(";"):
                if stmt.strip():
                    db.execute(stmt)
            # A new station starts full; an existing one keeps what it recorded.
            db.executemany("INSERT OR IGNORE INTO slots (slot, state, updated_ns) VALUES (?, 'full', 0)",
                           [(i,) for i in range(n_slots)])
            db.executemany("INSERT OR IGNORE INTO tubes (tube, state, updated_ns) VALUES (?, 'free', 0)",
                           [(t,) for t in self.tubes])

    def stock(self) -> Stock:
        with self.ledger.transaction() as db:
            full = {r[0] for r in db.execute("SELECT slot FROM slots WHERE state = 'full'")}
            free = {r[0] for r in db.execute("SELECT tube FROM tubes WHERE state = 'free'")}
        return Stock([i for i in range(self.n_slots) if i in full], [t for t in self.tubes if t in free])

    def take(self) -> tuple[int, str] | str:
        """The slot and tube for the next run, or why there are none."""
        s = self.stock()
        if not s.slots_full:
            return f"the swab holder is empty (all {self.n_slots} slots used): refill it (`swab refill`)"
        if not s.tubes_free:
            return f"no free tube in the rack (all {len(self.tubes)} used): refill it (`swab refill`)"
        return s.slots_full[0], s.tubes_free[0]

    def use_slot(self, slot: int, run_id: str, now_ns: int, state: str = "used") -> None:
        with self.ledger.transaction() as db:
            db.execute("UPDATE slots SET state = ?, run_id = ?, updated_ns = ? WHERE slot = ?",
                       (state, run_id, now_ns, slot))

    def use_tube(self, tube: str, run_id: str, now_ns: int) -> None:
        with self.ledger.transaction() as db:
            db.execute("UPDATE tubes SET state = 'used', run_id = ?, updated_ns = ? WHERE tube = ?",
                       (run_id, now_ns, tube))

    def refill(self, now_ns: int, slots: list[int] | None = None, tubes: list[str] | None = None) -> str | None:
        """Mark slots full and tubes free (None: all); returns why not when one is unknown."""
        bad_s = [s for s in slots or [] if not 0 <= s < self.n_slots]
        bad_t = [t for t in tubes or [] if t not in self.tubes]
        if bad_s or bad_t:
            return (f"unknown slots {bad_s} (0..{self.n_slots - 1})" if bad_s else "") + \
                   (f" unknown tubes {bad_t} ({', '.join(self.tubes)})" if bad_t else "")
        with self.ledger.transaction() as db:
            for s in range(self.n_slots) if slots is None else slots:
                db.execute("UPDATE slots SET state = 'full', run_id = NULL, updated_ns = ? WHERE slot = ?", (now_ns, s))
            for t in self.tubes if tubes is None else tubes:
                db.execute("UPDATE tubes SET state = 'free', run_id = NULL, updated_ns = ? WHERE tube = ?", (now_ns, t))
        return None
