"""`swab run`, `follow`, `status`, `abort` and `ledger` through the real CLI against one simulated stack (shared by
the module): Ctrl-C detaches while the run goes on and `swab follow` attaches again; a used sample id is refused
unless forced; the status shows every field and every service; the run's and the ledger's outcome words agree."""

from __future__ import annotations

import queue
import re
import signal
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.common.bus import BusConfig, open_session
from services.common.keys import Keys
from services.console.operate import DETACHED
from services.interfaces.task import TaskStateName as S

from .conftest import free_port
from .stack_util import Watch, config_dir, up
from .test_cli_errors import SWAB, error_line, swab

pytestmark = pytest.mark.integration
STEP_LINE = re.compile(r"^\d\d:\d\d:\d\d step \d+/\d+ [a-z_]+ \d+\.\d s", re.M)


class Cell:
    def __init__(self, ep: str, tmp: Path, watch: Watch) -> None:
        self.ep, self.tmp, self.watch = ep, tmp, watch

    def swab(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        return swab(*args, "--connect", self.ep, timeout=timeout)

    def wait_idle(self, timeout_s: float = 180.0) -> None:
        self.watch.wait(lambda: bool(self.watch.states) and self.watch.states[-1].state in (S.IDLE, S.DONE)
                        and self.watch.states[-1].step != 1, timeout_s, "the runner idle or done")


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    tmp = tmp_path_factory.mktemp("cli")
    ep = f"tcp/127.0.0.1:{free_port()}"
    st = up(config_dir(tmp, services=["sim", "platform", "kinematics", "motors", "vision", "task"]), ep, tmp / "logs")
    session = open_session(BusConfig(connect=[ep]))
    watch = Watch(session, Keys("swab"))
    try:
        yield Cell(ep, tmp, watch)
    finally:
        watch.close()
        session.close()
        st.stop()


class Lines:
    """A child's stdout line by line, read by a thread (a wait with a timeout, never a blocking readline)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.q: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        assert proc.stdout is not None
        out = proc.stdout
        threading.Thread(target=lambda: [self.q.put(ln) for ln in out], daemon=True).start()

    def until(self, pred: re.Pattern[str] | str, timeout_s: float) -> str:
        while True:
            ln = self.q.get(timeout=timeout_s)
            self.seen.append(ln)
            if (pred.search(ln) if isinstance(pred, re.Pattern) else pred in ln):
                return ln


def test_ctrl_c_detaches_the_run_goes_on_status_shows_it_and_follow_attaches(cell: Cell):
    proc = subprocess.Popen([SWAB, "run", "nucleic-acid", "--sample", "CTRL-C-1", "--patient", "P1", "--connect",
                             cell.ep], cwd="/tmp", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out = Lines(proc)
        head = out.until("run ", 60.0)
        run_id = head.split()[1].rstrip(":")
        out.until(STEP_LINE, 60.0)  # following: a plain timestamped line per step (stdout is a pipe)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(30.0)
        err = proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 130, err
    assert "Traceback" not in err and DETACHED in err, err
    assert all("\r" not in ln for ln in out.seen), out.seen
    # The run goes on: the status (from another directory) shows it with every field and every service.
    st = cell.swab("status")
    assert st.returncode == 0, st.stderr
    fields = dict(re.split(r"\s{2,}", ln, maxsplit=1) for ln in st.stdout.splitlines() if re.match(r"^[a-z]", ln))
    assert fields["run"] == f"{run_id} (running)", st.stdout
    assert fields["sample"].startswith("CTRL-C-1 (patient p-"), st.stdout
    assert fields["state"] not in ("idle", "done", "fault") and re.match(r"^\d+/10", fields["step"]), st.stdout
    assert fields["paused"] == "no" and fields["last error"] == "-" and fields["elapsed"].endswith(" s"), st.stdout
    for svc in ("sim", "platform", "kinematics", "motors", "vision", "task"):
        assert f"{svc} up" in fields["services"], st.stdout
    assert "monitor DOWN" in fields["services"], st.stdout  # not started in this stack
    # `swab follow` attaches to the running procedure and ends with it, in the ledger's words: here an abort
    # ends it (a whole run to `done` is test_task_procedure's; this one costs the suite no second run).
    fo = subprocess.Popen([SWAB, "follow", "--connect", cell.ep], cwd="/tmp", stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    try:
        fout = Lines(fo)
        fout.until(f"following run {run_id}", 60.0)
        fout.until(STEP_LINE, 60.0)
        ab = cell.swab("abort", "--reason", "test: seen enough")
        assert ab.returncode == 0, ab.stderr
        fout.until(f"run {run_id}: aborted in ", 120.0)
        frc = fo.wait(30.0)
    finally:
        if fo.poll() is None:
            fo.kill()
            fo.wait()
    assert frc == 1, fout.seen  # the run did not succeed
    assert all("\r" not in ln for ln in fout.seen), fout.seen
    cell.wait_idle()


def test_a_used_sample_id_is_refused_unless_forced_and_the_outcome_words_match_the_ledger(cell: Cell):
    cell.wait_idle()
    first = subprocess.Popen([SWAB, "run", "nucleic-acid", "--sample", "DUP-1", "--patient", "P1", "--connect",
                              cell.ep], cwd="/tmp", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out = Lines(first)
        run_id = out.until("run ", 60.0).split()[1].rstrip(":")
        ab = cell.swab("abort", "--reason", "test: abort")
        assert ab.returncode == 0, ab.stderr
        out.until(f"run {run_id}: ", 180.0)
        assert first.wait(30.0) == 1  # the run did not succeed
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    said = out.seen[-1].split(": ", 1)[1].split()[0]
    assert said == "aborted", out.seen
    cell.wait_idle()
    again = cell.swab("run", "nucleic-acid", "--sample", "DUP-1", "--patient", "P1")
    assert again.returncode == 1, again.stderr
    assert error_line(again) == (f"swab run: refused: sample DUP-1 was already used by run {run_id} (aborted): use a "
                                 "new sample id, or force the reuse (`swab run --force`)")
    forced = subprocess.Popen([SWAB, "run", "nucleic-acid", "--sample", "DUP-1", "--patient", "P1", "--force",
                               "--connect", cell.ep], cwd="/tmp", stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    try:
        out2 = Lines(forced)
        run2 = out2.until("run ", 60.0).split()[1].rstrip(":")
        assert run2 != run_id
        assert cell.swab("abort").returncode == 0
        out2.until(f"run {run2}: aborted in ", 180.0)
        assert forced.wait(30.0) == 1
    finally:
        if forced.poll() is None:
            forced.kill()
            forced.wait()
    cell.wait_idle()
    # The ledger (found through the config set, from another directory) says the same word, columns aligned.
    led = swab("ledger", "--config", str(cell.tmp / "configs"))
    assert led.returncode == 0, led.stderr
    rows = led.stdout.splitlines()
    col = rows[0].index("outcome")
    mine = [r for r in rows[1:] if r.startswith((run_id, run2))]
    assert len(mine) == 2 and all(r[col:].startswith("aborted") for r in mine), led.stdout
    assert all(r[rows[0].index("sample"):].startswith("DUP-1") for r in mine), led.stdout
    # `swab follow RUN` of the current, ended run prints its end at once; of an older run, says where to look.
    fo = cell.swab("follow", run2)
    assert fo.returncode == 1 and f"run {run2}: aborted in " in fo.stdout, fo.stdout + fo.stderr
    fo = cell.swab("follow", run_id)
    assert fo.returncode == 1
    assert error_line(fo) == (f"swab follow: run {run_id} is not the runner's current run ({run2}) — `swab ledger` "
                              "says how it ended")
