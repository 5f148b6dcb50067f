"""The baseline's own family: the same controller with a range of shift costs q_c.

The baseline minimises J(u) = mdot_f(n_g + u) + q_c |u| (``controller.baseline``); q_c trades
shifts (and the torque interruptions they bring) against fuel. Sweeping it draws the baseline's
own fuel-vs-drivability front, the line a learnt policy has to beat rather than one point on it.

:func:`run_shift_cost_sweep` drives one truck per q_c value through the cycle *in one batch*
(one :class:`plant_sim.env.VecPlantEnv`, one kernel call per step), so a 6-value sweep costs
about one baseline run rather than six. Each truck is the single-truck
``plant_sim.rollout.run_policy`` run of ``BaselineController(config=BaselineConfig(q_c))``
step for step (the physics is deterministic and trucks do not interact; a test checks it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from controller.baseline import (
    BaselineConfig,
    BaselineController,
)
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.metrics import RunMetrics
from plant_sim.params import PlantParams

#: q_c values (g/s per gear step) of the report's sweep: 0 (shift whenever a gear burns less)
#: to 8x the default 0.08 g/s.
DEFAULT_SHIFT_COSTS_GPS = (0.0, 0.04, 0.08, 0.16, 0.32, 0.64)


@dataclass
class ShiftCostSweepBaseline(BaselineController):
    """The baseline with one q_c per truck (``shift_costs_gps[i]`` drives truck i)."""

    shift_costs_gps: tuple[float, ...] = ()
    name: str = "baseline_sweep"

    def _shift_costs_gps(self) -> np.ndarray:
        """Truck i drives with ``shift_costs_gps[i]``."""
        return np.asarray(self.shift_costs_gps, dtype=np.float64)


@dataclass(frozen=True)
class SweepPoint:
    """The baseline with one q_c on one cycle."""

    shift_cost_gps: float
    metrics: RunMetrics
    wall_time_s: float = field(default=0.0)
    """The whole batch's wall time (shared by its points)."""


def run_shift_cost_sweep(
    cycle: str | Cycle,
    params: PlantParams | None = None,
    shift_costs_gps: tuple[float, ...] | list[float] = DEFAULT_SHIFT_COSTS_GPS,
) -> list[SweepPoint]:
    """Run the baseline once per q_c (all in one batch); points in the order given.

    Raises :class:`controller.baseline.BaselineConfigError` (a ValueError) naming a negative or
    non-finite q_c, and ValueError for an empty sweep."""
    from plant_sim.env import VecPlantEnv  # numba: imported when a sweep runs
    from plant_sim.metrics import metrics_from_state

    params = PlantParams() if params is None else params
    costs = tuple(float(q) for q in shift_costs_gps)
    if not costs:
        raise ValueError("the shift-cost sweep needs at least one q_c value")
    for q in costs:
        BaselineConfig(shift_cost_gps=q)  # validates
    cyc = load_cycle(cycle) if isinstance(cycle, str) else cycle
    start = time.perf_counter()
    env = VecPlantEnv(len(costs), cyc, params, terminate_on_collision=False, autoreset=False)
    policy = ShiftCostSweepBaseline(spec=params.vehicle, shift_costs_gps=costs)
    policy.reset(len(costs))
    obs, info = env.reset(seed=0)
    for _ in range(env.model.num_steps):
        torque, gear_cmd = policy.act(obs, info["gear_mask"], env.signals())
        obs, _reward, _term, truncated, info = env.step((torque, gear_cmd))
        if truncated.any():
            break
    wall = time.perf_counter() - start
    return [SweepPoint(q, metrics_from_state(env.state[i]), wall) for i, q in enumerate(costs)]
