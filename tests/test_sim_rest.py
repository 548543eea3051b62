"""The simulator's physics loop at rest (issue 14): steps of a still world are passed over without waking for
each, yet sim/world carries exactly what stepping every time sends; the pacer's grid, rest and wake."""

from __future__ import annotations

import math
import threading

import numpy as np

from services.sim.pacing import PhysicsPacer
from services.sim.snapshot import RestThinning
from services.sim.world import World

from .test_sim_rates import PUBLISH_HZ, RATE_HZ, REST_AFTER_S, REST_HZ
from .test_sim_world import STATION, place, world

DT = 1.0 / RATE_HZ


def _actions(slot: np.ndarray) -> dict[int, object]:
    """Inputs that change the world, by step: robot placements, pneumatics, a stage teleport (a stage command)."""
    def press(dz: float):
        return lambda x: place(x, slot[:3, 3] + slot[:3, 2] * dz, slot[:3, 2], False)

    def lift(x: World) -> None:
        x.stage.pos = x.stage.pos + np.array([0.0, 0.0, 1.0])
        x.changes += 1  # what the service's stage command counter stands for

    acts = [press(30.0), press(3.0), lift, press(1.0), lambda x: x.set_pneumatics(True, False), press(0.5),
            lift, lambda x: x.set_pneumatics(False, False), lambda x: x.set_pneumatics(False, True),
            press(40.0), lambda x: x.set_pneumatics(True, False), lambda x: x.set_pneumatics(False, True)]
    # Far apart (up to 3.3 s): the world comes to rest, the thinning gets quiet, then the next input.
    return {150 + 330 * i - 7 * (i % 3): a for i, a in enumerate(acts)}


def _keepalive(x: World, k: int) -> None:
    x.set_cables(x.cables.copy(), stamp_ns=k, seq=k)  # a motor set at rest: the same lengths, a new stamp


def _reference(start: str, actions: dict[int, object], n: int) -> list[tuple[int, object]]:
    """The loop stepping every time: (step, snapshot) of each one sent."""
    w, th = world(start), RestThinning(RATE_HZ, PUBLISH_HZ, REST_HZ, REST_AFTER_S)
    sent = []
    for k in range(n):
        if k in actions:
            actions[k](w)  # type: ignore[operator]
        if k % 10 == 5:
            _keepalive(w, k)
        w.step(DT)
        if k % th.every == 0:
            snap = w.snapshot(k, 0)
            if th.due(k, snap) is not None:
                sent.append((k, snap))
    return sent


def _resting(start: str, actions: dict[int, object], n: int) -> tuple[list[tuple[int, object]], int]:
    """The service's loop: after each step, the steps a still world would neither change nor send are passed
    over (SimService.run with PhysicsPacer.rest), up to the next input that changes anything; keepalives
    arriving meanwhile are taken in (SimService._still drains them) and do not end the rest."""
    w, th = world(start), RestThinning(RATE_HZ, PUBLISH_HZ, REST_HZ, REST_AFTER_S)
    sent, seen, passed, k = [], -1, 0, 0
    while k < n:
        if k in actions:
            actions[k](w)  # type: ignore[operator]
        if k % 10 == 5:
            _keepalive(w, k)
        w.step(DT)
        if k % th.every == 0:
            snap = w.snapshot(k, 0)
            seen = w.changes
            if th.due(k, snap) is not None:
                sent.append((k, snap))
        k += 1
        if seen == w.changes and w.at_fixed_point():
            m = min(th.idle_steps(k), min((a for a in actions if a >= k), default=n) - k, n - k)
            for j in range(k, k + m):
                if j % 10 == 5:
                    _keepalive(w, j)
            assert seen == w.changes and w.at_fixed_point()
            k, passed = k + m, passed + m
    return sent, passed


def test_passing_over_a_still_world_sends_exactly_what_stepping_every_time_sends():
    for start, slot in (("home", STATION.slots[1]), ("swab_holder", STATION.slots[1])):
        actions = _actions(slot)
        n = max(actions) + 400
        ref = _reference(start, actions, n)
        got, passed = _resting(start, actions, n)
        assert [k for k, _ in got] == [k for k, _ in ref]
        assert all(a == b for (_, a), (_, b) in zip(got, ref, strict=True))  # stamps are the step: all equal
        # Many steps were passed over (the still stretches); pressed or pumping ones were not (1255 of 4166).
        assert passed > n / 4, (passed, n)
        assert any(s.tool.pump_on for _, s in got) and any(s.tool.force_n > 0 for _, s in got)


def test_idle_steps_reach_the_next_step_that_sends():
    th = RestThinning(RATE_HZ, PUBLISH_HZ, REST_HZ, REST_AFTER_S)
    w = world("home")
    th.due(0, w.snapshot(0, 0))
    assert [th.idle_steps(k) for k in (1, 2, 3)] == [1, 0, 1]  # not quiet: to the next publish step
    for k in range(2, 120, 2):
        th.due(k, w.snapshot(k, 0))
    assert th.quiet(121) and th.idle_steps(121) == 9 and th.idle_steps(130) == 0  # quiet: the rest grid


class FakeClock:
    """Monotonic time that advances only when something waits on it; wakes scheduled at given times."""

    def __init__(self) -> None:
        self.t = 100.0
        self.at: list[tuple[float, threading.Event]] = []

    def __call__(self) -> float:
        return self.t

    def event(self) -> threading.Event:
        clock = self

        class Ev(threading.Event):
            def wait(self, timeout: float | None = None) -> bool:
                if self.is_set():
                    return True
                until = clock.t + (timeout or 0.0)
                due = [(t, e) for t, e in clock.at if t <= until]
                if due:
                    t, e = min(due, key=lambda x: x[0])
                    clock.at.remove((t, e))
                    clock.t = max(clock.t, t)
                    e.set()
                    return self.is_set()
                clock.t = until
                return False
        return Ev()


def test_the_pacer_keeps_the_grid_rests_and_wakes_at_the_next_deadline():
    clock = FakeClock()
    stop, wake = clock.event(), clock.event()
    p = PhysicsPacer(100.0, stop, wake, monotonic=clock)
    t0 = clock.t
    assert p.wait() and math.isclose(clock.t, t0 + 0.01)
    # A full rest of 9 steps: one sleep to the deadline of the step after them; the next wait returns at once.
    asked = []
    assert p.rest(9, lambda: asked.append(clock.t) or True) == 9
    assert math.isclose(clock.t, t0 + 0.11) and len(asked) == 2  # asked first, then after the last nap (0.1 s)
    assert p.wait() and math.isclose(clock.t, t0 + 0.11) and p.rested == 9
    # An input at +35 ms that changes the world: the rest ends, the steps behind it count as passed over,
    # and the next step runs at the next grid deadline (not later than with every step run).
    clock.at.append((t0 + 0.145, wake))
    calls = []
    assert p.rest(9, lambda: calls.append(clock.t) or len(calls) < 2) == 3
    assert p.wait() and math.isclose(clock.t, t0 + 0.15)
    # An input that changes nothing (still() holds) does not end the rest.
    clock.at.append((t0 + 0.17, wake))
    assert p.rest(9, lambda: True) == 9 and p.wait() and math.isclose(clock.t, t0 + 0.25)
    assert p.overruns == 0
    # A stop during a rest ends it within a nap.
    clock.at.append((t0 + 0.3, stop))
    p.rest(40, lambda: True)
    assert clock.t <= t0 + 0.3 + 0.1 + 1e-9 and not p.wait()


def test_the_pacer_skips_missed_deadlines_as_rate_timer_does():
    clock = FakeClock()
    p = PhysicsPacer(100.0, clock.event(), clock.event(), monotonic=clock)
    t0 = clock.t
    assert p.wait()
    clock.t += 0.035  # a stall
    assert p.wait() and p.overruns == 2 and math.isclose(clock.t, t0 + 0.045)  # deadline 4 is behind: at once
