"""The run's progress display: a live rich bar on a terminal that redraws its whole line (nothing of a longer,
older text is left behind after a resume); one plain timestamped line per change off a terminal (no `\\r`)."""

from __future__ import annotations

import io
import re

import pytest
from rich.console import Console

from services.console.follow import outcome, summary
from services.console.progress import RunDisplay
from services.interfaces.task import TaskState
from services.interfaces.task import TaskStateName as S


def state(st: S, step: int, elapsed: float = 1.0, **kw: object) -> TaskState:
    return TaskState(stamp_ns=1, seq=step, state=st, step=step, n_steps=10, progress=step / 10, run_id="R-1",
                     elapsed_s=elapsed, **kw)  # type: ignore[arg-type]


def test_the_live_bar_erases_its_line_before_each_frame():
    buf = io.StringIO()
    out = Console(file=buf, force_terminal=True, width=120, color_system=None)
    with RunDisplay(out) as d:
        assert d.live
        d.update(state(S.PICK_SWAB, 2, paused=True))
        out.file.flush()
        d._bar.refresh()  # type: ignore[union-attr]
        d.update(state(S.PICK_SWAB, 2, 3.0))
        d._bar.refresh()  # type: ignore[union-attr]
    frames = buf.getvalue().split("\r\x1b[2K")
    # Every frame after the first starts on an erased line: the paused note is gone from the last one.
    assert len(frames) >= 2, buf.getvalue()
    assert "paused" in buf.getvalue() and "paused" not in frames[-1], frames[-1]
    assert "2/10" in frames[-1] and "3.0 s" in frames[-1]


def test_off_a_terminal_one_timestamped_line_per_change(capsys: pytest.CaptureFixture[str]):
    out = Console(file=io.StringIO(), force_terminal=False)
    with RunDisplay(out) as d:
        assert not d.live
        for s in (state(S.PICK_SWAB, 2), state(S.PICK_SWAB, 2, 1.5), state(S.PICK_SWAB, 2, paused=True),
                  state(S.PICK_SWAB, 2), state(S.DONE, 10, 30.0)):
            d.update(s)
    text = capsys.readouterr().out
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 4, lines  # the second state changed only its elapsed time
    assert all(re.match(r"^\d\d:\d\d:\d\d step \d+/10 [a-z_]+ \d+\.\d s", ln) for ln in lines), lines
    assert lines[1].endswith("paused (`swab resume`)") and not lines[2].endswith("paused (`swab resume`)")


@pytest.mark.parametrize(("st", "word"), [(S.DONE, "success"), (S.FAULT, "fault"), (S.IDLE, "aborted")])
def test_the_runs_outcome_is_the_ledgers_word(st: S, word: str):
    end = state(st, 10 if st == S.DONE else 0, 12.0, last_error=None if st == S.DONE else "why")
    assert outcome(end) == word
    assert summary(end).startswith(f"run R-1: {word} in 12.0 s")
    assert outcome(state(S.SAMPLE, 4)) == "running"
