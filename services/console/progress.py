"""A run's progress: a live rich bar on a terminal; plain timestamped lines (one per change, no `\\r`) when
stdout is a file or a pipe (a log, CI)."""

from __future__ import annotations

import sys
import time
from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn

from services.interfaces.task import TaskState


def console(stderr: bool = False) -> Console:
    """rich's console; off a terminal, wide enough that a table never wraps a long run id."""
    stream = sys.stderr if stderr else sys.stdout
    wide = None if stream.isatty() else 1000
    return Console(file=stream, highlight=False, width=wide, soft_wrap=not stream.isatty())


def note(st: TaskState) -> str:
    if st.paused:
        return "paused (`swab resume`)"
    if st.waiting_confirm:
        return "waiting for `swab confirm`"
    return st.phase


class RunDisplay:
    """Shows each task/state of a run; use as a context manager (the bar is finished on exit)."""

    def __init__(self, out: Console | None = None, live: bool | None = None) -> None:
        self.out = out or console()
        self.live = self.out.is_terminal if live is None else live
        self._last: tuple[object, ...] | None = None
        self._bar: Progress | None = None
        self._task: TaskID | None = None

    def __enter__(self) -> RunDisplay:
        if self.live:
            # Every refresh redraws the whole line: nothing of an older, longer text is left behind.
            self._bar = Progress(TextColumn("{task.description:<14}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("{task.fields[elapsed]}"), TextColumn("{task.fields[note]}"),
                                 console=self.out, refresh_per_second=8)
            self._task = self._bar.add_task("", total=1, elapsed="", note="")
            self._bar.start()
        return self

    def update(self, st: TaskState) -> None:
        if self._bar is not None and self._task is not None:
            self._bar.update(self._task, description=st.state.value, completed=st.step, total=st.n_steps,
                             elapsed=f"{st.elapsed_s:6.1f} s", note=note(st))
            return
        key = (st.state, st.step, st.paused, st.waiting_confirm, st.last_error)
        if key == self._last:
            return
        self._last = key
        err = f" - {st.last_error}" if st.last_error else ""
        extra = note(st) if (st.paused or st.waiting_confirm) else ""
        sys.stdout.write(f"{time.strftime('%H:%M:%S')} step {st.step}/{st.n_steps} {st.state.value} "
                         f"{st.elapsed_s:.1f} s{(' ' + extra) if extra else ''}{err}\n")
        sys.stdout.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
