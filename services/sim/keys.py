"""The simulator's key expressions beyond `services/common/keys.py` (to be merged there by the lead)."""

from __future__ import annotations

from dataclasses import dataclass

from services.common.keys import Keys


@dataclass(frozen=True)
class SimKeys(Keys):
    """`Keys` plus the simulated pneumatics queryable that the vision `sim` sensor backend drives."""

    @property
    def sim_tool_cmd(self) -> str:
        return self._k("sim/tool/cmd")
