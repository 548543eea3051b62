"""The deadman counts silence only while its listener runs: a stall of the whole machine is not a silent client."""

from __future__ import annotations

import pytest

from services.common.deadman import Deadman

CYCLE = 0.01  # the motors' 100 Hz control cycle


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def run(dm: Deadman, clock: Clock, seconds: float, beat_every: float | None, step: float = CYCLE) -> float | None:
    """Advance in control cycles, beating every `beat_every` s; the time of the first trip, or None."""
    end, next_beat = clock.t + seconds, clock.t
    while clock.t < end - 1e-12:
        clock.t += step
        if beat_every is not None and clock.t >= next_beat - 1e-12:
            dm.beat("task")
            next_beat += beat_every
        if dm.check("task") is not None:
            return clock.t
    return None


@pytest.fixture
def setup() -> tuple[Deadman, Clock]:
    clock = Clock()
    dm = Deadman(0.1, monotonic=clock, cycle_s=CYCLE)
    dm.token("task", True)
    dm.beat("task")
    return dm, clock


def test_a_silent_client_trips_within_the_timeout_plus_a_cycle(setup) -> None:
    dm, clock = setup
    assert run(dm, clock, 1.0, beat_every=0.02) is None
    t0 = clock.t  # the client's last beat was at most one cycle ago
    tripped = run(dm, clock, 1.0, beat_every=None)
    assert tripped is not None and 0.08 <= tripped - t0 <= 0.1 + 2 * CYCLE


def test_a_stall_of_the_listener_itself_is_not_silence(setup) -> None:
    dm, clock = setup
    run(dm, clock, 0.5, beat_every=0.02)
    clock.t += 0.22  # the whole machine stalled: nobody ran, nobody beat
    assert dm.check("task") is None and dm.stalls == 1
    dm.beat("task")  # the client's next beat, right after the stall
    assert run(dm, clock, 0.5, beat_every=0.02) is None


def test_a_client_that_dies_during_a_stall_still_trips(setup) -> None:
    dm, clock = setup
    run(dm, clock, 0.5, beat_every=0.02)
    clock.t += 0.22
    t0 = clock.t
    tripped = run(dm, clock, 1.0, beat_every=None)
    assert tripped is not None and tripped - t0 <= 0.1 + 2 * CYCLE


def test_a_listener_that_is_always_late_still_trips(setup) -> None:
    dm, clock = setup
    t0 = clock.t
    # Every cycle 60 ms late: each counts as two cycles of silence, so the stop comes, only later.
    tripped = run(dm, clock, 2.0, beat_every=None, step=0.06)
    assert tripped is not None and tripped - t0 <= 0.5


def test_without_a_cycle_silence_is_wall_time() -> None:
    clock = Clock()
    dm = Deadman(0.1, monotonic=clock)
    dm.token("task", True)
    dm.beat("task")
    clock.t += 0.22
    assert "no heartbeat for 0.220 s" in (dm.check("task") or "")
    dm.token("task", False)
    assert "liveliness token disappeared" in (dm.check("task") or "")
