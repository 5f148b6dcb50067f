"""The plant node's frame schedule: which frame is due when, in sim time and on the wall clock.

Shared by the node (:mod:`plant_sim.node_loop`) and the in-process pipeline evaluation
(:mod:`plant_sim.pipeline_eval`), so both send EEC3 and EC1 at the same sim times. It imports
nothing of either side, which keeps the two free of an import circle.
"""

from __future__ import annotations

from controller.codec import Codec
from plant_sim.frames import TRIGGER_MESSAGE

#: Real time: the base tick (ETC1's 10 ms, the fastest DBC rate).
BASE_TICK_S = 0.01
#: Sim-time schedules of the messages slower than the control period.
EEC3_PERIOD_S = 0.25
EC1_PERIOD_S = 5.0


class Schedule:
    """A sim-time schedule: due at 0, P, 2P, ... (sent in the first period at or after)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.next_s = 0.0

    def due(self, t_s: float) -> bool:
        """True once per period: at the first call with ``t_s`` at or after the next due time."""
        if t_s + 1e-9 < self.next_s:
            return False
        while self.next_s <= t_s + 1e-9:
            self.next_s += self.period_s
        return True


def rate_ticks(codec: Codec, name: str, ticks_per_period: int) -> int:
    """Real time: send ``name`` every this many 10 ms ticks (its DBC rate; CCVS1 and EEC3 are
    tied to control-period ticks, see :mod:`plant_sim.can_node`)."""
    if name == TRIGGER_MESSAGE:
        return ticks_per_period
    cycle_ms = codec[name].layout.cycle_time_ms or 100
    return max(1, round(cycle_ms / (BASE_TICK_S * 1000.0)))
