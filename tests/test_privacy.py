"""Patient data: the id reaches the ledger only (the runner, recorder and monitor as processes over Zenoh), and
`swab ledger forget` deletes a run's recording and clears its patient, refusing what must not be deleted."""

from __future__ import annotations

import re
import sqlite3
import threading
import time
from pathlib import Path

import msgspec
import pyarrow as pa
import pytest
import zenoh
from rerun.chunk import RrdReader

from services.common.bus import request
from services.common.keys import Keys
from services.common.messages import decode
from services.common.pseudonym import Pseudonymizer
from services.interfaces.monitor import MonitorStats
from services.interfaces.task import REDACTED, Start, Status, TaskReply, TaskState
from services.record.reader import read_recording
from services.record.recorder import Recorder
from services.record.schemas import QUERY
from services.task import cli
from services.task.ledger import Ledger

from .stack_util import Watch, config_dir

PATIENT = "PAT-4711-SECRET"
SAMPLE = "S-PRIV-1"


# --- the recorded path --------------------------------------------------------------------------------
class Counter:
    """Every sample under the prefix that this session receives, counted as it arrives."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.n, self._cv = 0, threading.Condition()
        self._sub = session.declare_subscriber(keys.everything, self._on)

    def _on(self, s: zenoh.Sample) -> None:
        if s.kind == zenoh.SampleKind.PUT:
            with self._cv:
                self.n += 1


def _recorder_written(session: zenoh.Session, keys: Keys, n: int, timeout: float = 20.0) -> int:
    for rep in session.get(f"{keys.record_status}?received={n};timeout={timeout}", timeout=timeout + 2):
        assert rep.ok is not None
        return int(msgspec.json.decode(rep.ok.payload.to_bytes())["written"])
    raise AssertionError("no status reply from the recorder")


def _monitor_logged(session: zenoh.Session, want: dict[str, int], timeout: float = 20.0) -> None:
    """Ask the monitor what it has logged until every key reaches its count (each ask is a reply, no sleep)."""
    deadline = time.monotonic() + timeout
    while True:
        replies = [r for r in session.get("swab/monitor/stats", timeout=2.0) if r.ok is not None]
        if replies:
            st = decode(replies[0].ok.payload.to_bytes(), MonitorStats)
            if all(st.samples.get(k, 0) >= n for k, n in want.items()):
                return
        assert time.monotonic() < deadline, f"the monitor logged {st.samples if replies else None}, want {want}"


def _rrd_bytes(path: Path) -> bytes:
    """Everything the .rrd holds, decompressed (the file itself is LZ4): each chunk as uncompressed Arrow IPC,
    whose string columns are the UTF-8 text itself."""
    out = pa.BufferOutputStream()
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        with pa.ipc.new_stream(out, batch.schema) as w:
            w.write_batch(batch)
    return out.getvalue().to_pybytes()


def _files_with(root: Path, needle: bytes) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and needle in p.read_bytes())


@pytest.mark.integration
def test_the_patient_id_is_in_the_ledger_only_and_forget_deletes_the_run(tmp_path: Path, start_service,
                                                                        session, keys: Keys) -> None:
    run_dir, logs = tmp_path / "runs" / "run-1", tmp_path  # the services' logs: <name>.log in tmp_path
    run_dir.mkdir(parents=True)
    mcap, rrd, ledger = run_dir / "session.mcap", run_dir / "monitor.rrd", tmp_path / "ledger.sqlite"
    cfg = config_dir(tmp_path, {"task.toml": {"task": {"recording": str(mcap)}}})
    # Uncompressed, so that the bytes of the file are what is searched (the demo's zstd would hide them).
    recorder = Recorder(session, mcap, prefix=keys.prefix, compression="none", liveliness=False).start()
    counter, watch = Counter(session, keys), Watch(session, keys)
    try:
        monitor = start_service("monitor", extra=["--save", str(rrd), "--no-serve", "--no-spawn",
                                                  "--recording-id", "run-1"])
        task = start_service("task", cfg / "task.toml")
        # The operator's start: the reply carries the ref, which is HMAC(key, id) under the key the runner made.
        rep = request(session, keys.task_cmd, Start(id="p1", stamp_ns=time.time_ns(), seq=0, sample_id=SAMPLE,
                                                     patient_id=PATIENT), TaskReply)
        assert rep.accepted, rep.reason
        ref = rep.state.patient_ref
        key = (tmp_path / "secrets/pseudonym.key").read_bytes()
        assert ref == Pseudonymizer(key).ref(PATIENT) and re.fullmatch(r"p-[0-9a-f]{16}", ref)
        run_id = rep.state.run_id
        assert run_id is not None
        status = request(session, keys.task_cmd, Status(id="p2", stamp_ns=time.time_ns(), seq=0), TaskReply)
        assert status.state.patient_ref == ref and status.state.run_id == run_id
        watch.wait(lambda: any(e.trigger == "task/status" for e in watch.events)
                   and any(s.patient_ref == ref for s in watch.states), 20, "the status event and a state with the ref")
        # The recorder has everything this session has seen so far (plus the two commands it recorded).
        with counter._cv:
            n = counter.n
        assert _recorder_written(session, keys, n + 2) >= n + 2
        recorder.stop()  # before the monitor's stats queries, which are no part of the run
        _monitor_logged(session, {"task/state": 1, "task/events": len(watch.events)})
        assert task.stop() == 0  # the runner marks the row interrupted
        assert monitor.stop() == 0  # the .rrd is complete
    finally:
        watch.close()
        counter._sub.undeclare()
        recorder.stop()

    # The ledger has the id next to the ref; nothing else does.
    with sqlite3.connect(ledger) as c:
        assert c.execute("SELECT patient_id, patient_ref FROM runs WHERE run_id = ?", (run_id,)).fetchone() \
            == (PATIENT, ref)
    rec = read_recording(mcap)
    assert rec.ok, rec.errors
    starts = [m for m in rec.messages if m.kind == QUERY and m.topic == keys.task_cmd and b'"start"' in m.data]
    assert len(starts) == 1 and msgspec.json.decode(starts[0].data)["patient_id"] == REDACTED
    states = [decode(m.data, TaskState) for m in rec.messages if m.topic == keys.task_state]
    assert any(s.patient_ref == ref for s in states)
    assert all(PATIENT.encode() not in m.data for m in rec.messages)
    assert ref in (logs / "task.log").read_text()  # the log names the patient by the ref
    text = _rrd_bytes(rrd)
    assert f"start nucleic-acid sample {SAMPLE}".encode() in text and PATIENT.encode() not in text
    leaks = [f for f in _files_with(tmp_path, PATIENT.encode()) if not f.startswith("ledger.sqlite")]
    assert leaks == [], f"the patient id is in {leaks}"
    assert mcap.exists() and rrd.exists() and (logs / "task.log").exists()

    # Forgetting: nothing without --yes; then the run directory is gone and the ledger row keeps the sample.
    assert cli.main(["ledger", "--db", str(ledger), "forget", run_id]) == 2
    assert mcap.exists()
    assert cli.main(["ledger", "--db", str(ledger), "forget", run_id, "--yes"]) == 0
    assert not run_dir.exists() and run_dir.parent.exists()
    with sqlite3.connect(ledger) as c:
        row = c.execute("SELECT sample_id, patient_id, patient_ref, forgotten_ns, outcome FROM runs").fetchone()
    assert row[:3] == (SAMPLE, "", None) and row[3] is not None and row[4] == "interrupted"
    assert _files_with(tmp_path, PATIENT.encode()) == []  # not even in the ledger's free pages or its WAL


# --- forget, on the ledger alone ----------------------------------------------------------------------
def _ledger(tmp_path: Path) -> Ledger:
    return Ledger(tmp_path / "ledger.sqlite")


def _run(lg: Ledger, run_id: str, start_ns: int, recording: Path | None, outcome: str = "success",
         step: str = "done") -> None:
    lg.start(run_id, "S-" + run_id, "PAT-" + run_id, "nucleic-acid", start_ns,
             str(recording) if recording else None, patient_ref=Pseudonymizer(bytes(32)).ref("PAT-" + run_id))
    if outcome != "running":
        lg.step(run_id, step, start_ns + 1)
        lg.finish(run_id, outcome, start_ns + 2)


def _forget(lg: Ledger, *ids: str) -> int:
    return cli.main(["ledger", "--db", str(lg.path), "forget", *ids, "--yes"])


def _demo_dir(tmp_path: Path, name: str) -> Path:
    d = tmp_path / "runs" / name
    (d / "logs").mkdir(parents=True)
    for f in ("session.mcap", "monitor.rrd", "ledger.json", "logs/task.log"):
        (d / f).write_text("x")
    return d


def test_forget_refuses_unknown_active_and_held_runs_and_changes_nothing(tmp_path: Path, capsys) -> None:
    lg = _ledger(tmp_path)
    d = _demo_dir(tmp_path, "a")
    _run(lg, "a", 1, d / "session.mcap")
    assert _forget(lg, "a", "nope") == 1
    assert "no run 'nope' in the ledger" in capsys.readouterr().err
    _run(lg, "b", 2, None, outcome="running")
    assert _forget(lg, "b") == 1
    assert "run b is active" in capsys.readouterr().err
    # The newest run was interrupted in the mouth: the restarted runner holds it until the swab is out.
    _run(lg, "c", 3, None, outcome="interrupted", step="sample")
    assert _forget(lg, "c") == 1
    assert "swab possibly in the mouth" in capsys.readouterr().err
    assert d.exists() and all(r.patient_id and r.forgotten_ns is None for r in lg.runs())
    lg.close()


def test_a_shared_recording_goes_only_with_all_its_runs(tmp_path: Path, capsys) -> None:
    lg = _ledger(tmp_path)
    d = _demo_dir(tmp_path, "shared")
    _run(lg, "a", 1, d / "session.mcap")
    _run(lg, "b", 2, d / "session.mcap")
    assert _forget(lg, "a") == 1
    assert "also holds runs b" in capsys.readouterr().err and d.exists()
    assert _forget(lg, "a", "b") == 0
    assert not d.exists() and [r.patient_id for r in lg.runs()] == ["", ""]
    lg.close()


def test_a_recording_among_other_files_is_deleted_alone_and_a_missing_one_is_noted(tmp_path: Path, capsys) -> None:
    lg = _ledger(tmp_path)
    (tmp_path / "runs").mkdir()
    rec, other = tmp_path / "runs" / "session.mcap", tmp_path / "runs" / "notes.txt"
    rec.write_text("x")
    other.write_text("y")
    _run(lg, "a", 1, rec)
    _run(lg, "b", 2, tmp_path / "gone" / "session.mcap")
    assert _forget(lg, "a") == 0
    assert not rec.exists() and other.exists() and "only the recording is deleted" in capsys.readouterr().out
    assert _forget(lg, "b") == 0
    assert "is not there" in capsys.readouterr().out
    assert _forget(lg, "b") == 0  # again: nothing left to do, said so
    assert "forgotten before" in capsys.readouterr().out
    a = next(r for r in lg.runs() if r.run_id == "a")
    assert a.sample_id == "S-a" and a.outcome == "success" and a.patient_ref is None and a.forgotten_ns is not None
    lg.close()
    assert cli.main(["ledger", "--db", str(tmp_path / "ledger.sqlite")]) == 0
    assert "(forgotten)" in capsys.readouterr().out


def test_refs_are_given_to_rows_from_before_pseudonyms(tmp_path: Path) -> None:
    lg = _ledger(tmp_path)
    lg.start("old", "S1", "P-OLD", "nucleic-acid", 1)
    p = Pseudonymizer(bytes(32))
    assert lg.fill_refs(p.ref) == 1 and lg.fill_refs(p.ref) == 0
    row = lg.get("old")
    assert row is not None and row.patient_ref == p.ref("P-OLD")
    lg.close()



def test_forget_leaves_no_trace_in_the_files_while_the_runner_has_the_ledger_open(tmp_path: Path) -> None:
    runner = _ledger(tmp_path)  # the runner's connection stays open: the WAL stays, with its old pages
    for i in range(20):
        _run(runner, f"r{i}", i, None)
    runner.step("r19", "done", 100)  # more frames in the WAL after the row was written
    assert _files_with(tmp_path, b"PAT-r7")
    assert _forget(runner, "r7") == 0
    assert _files_with(tmp_path, b"PAT-r7") == [] and _files_with(tmp_path, b"PAT-r8")
    row = runner.get("r7")  # the runner's connection reads the forgotten row
    assert row is not None and row.patient_id == "" and row.forgotten_ns is not None
    runner.close()
