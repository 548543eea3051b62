"""The procedure's state machine as data: states, transitions, and its mermaid diagram."""

from __future__ import annotations

import itertools
from typing import Any

from transitions import Machine

from services.interfaces.task import TaskStateName as S

# The nominal procedure, in order; `advance` moves one step along it.
SEQUENCE: tuple[S, ...] = (
    S.PREFLIGHT, S.PICK_SWAB, S.GO_TO_PATIENT, S.SAMPLE, S.RETRACT, S.INTO_TUBE, S.BREAK_OFF, S.RELEASE,
    S.HOME, S.DONE,
)
ACTIVE: tuple[S, ...] = SEQUENCE[:-1]
# States that run a step coroutine.
STEPPING: frozenset[S] = frozenset(ACTIVE) | {S.ABORTING, S.WITHDRAWING}
# States in which the runner may command motion. Everything else (idle, done, fault) never moves.
MOTION_ALLOWED: frozenset[S] = STEPPING

TRANSITIONS: list[dict[str, Any]] = [
    {"trigger": "start", "source": [S.IDLE, S.DONE], "dest": S.PREFLIGHT},
    *({"trigger": "advance", "source": a, "dest": b} for a, b in itertools.pairwise(SEQUENCE)),
    {"trigger": "abort", "source": list(ACTIVE), "dest": S.ABORTING},
    {"trigger": "aborted", "source": S.ABORTING, "dest": S.IDLE},
    {"trigger": "fault", "source": [*ACTIVE, S.ABORTING, S.WITHDRAWING, S.IDLE, S.DONE], "dest": S.FAULT},
    # The swab may be in the patient's mouth: the only motion allowed is the slow withdrawal.
    {"trigger": "withdraw", "source": S.FAULT, "dest": S.WITHDRAWING},
    {"trigger": "withdrawn", "source": S.WITHDRAWING, "dest": S.FAULT},
    {"trigger": "rearm", "source": S.FAULT, "dest": S.IDLE},
]


class Procedure:
    """The model the machine drives; `state` is a TaskStateName."""

    state: S


def build_machine(model: Procedure, **kwargs: Any) -> Machine:
    # queued=True: a trigger fired from inside a callback runs after the current transition completes,
    # so transitions never nest. No Timeout states: timeouts come from the runner's message clock.
    return Machine(
        model=model, states=S, transitions=TRANSITIONS, initial=S.IDLE, queued=True,
        auto_transitions=False, ignore_invalid_triggers=False, **kwargs,
    )


def mermaid() -> str:
    """The machine's diagram as transitions draws it (mermaid engine, no graphviz needed)."""
    from transitions.extensions import GraphMachine

    m = Procedure()
    GraphMachine(model=m, states=S, transitions=TRANSITIONS, initial=S.IDLE, queued=True,
                 auto_transitions=False, graph_engine="mermaid", title="nucleic-acid sampling")
    return str(m.get_graph().draw(None))  # type: ignore[attr-defined]
