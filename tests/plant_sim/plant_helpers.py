"""Helpers for plant tests: a kernel-level vehicle placed in any state."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_sim.cycles import Cycle, load_cycle
from plant_sim.driver import make_lead_knots
from plant_sim.dynamics import STATE_DTYPE, actuator_kernel, reset_kernel
from plant_sim.model import PlantModel
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile


@dataclass
class KernelVehicle:
    """N vehicles driven straight through the actuator kernel."""

    model: PlantModel
    state: np.ndarray
    knots: np.ndarray

    def step(self, engine_nm, brake_nm=0.0, gear_req=0, steps: int = 1) -> None:
        n = self.state.shape[0]
        eng = np.broadcast_to(np.asarray(engine_nm, np.float64), (n,)).copy()
        brk = np.broadcast_to(np.asarray(brake_nm, np.float64), (n,)).copy()
        gr = np.broadcast_to(np.asarray(gear_req, np.int64), (n,)).copy()
        for _ in range(steps):
            actuator_kernel(
                self.state, eng, brk, gr, self.model.record, self.model.tables, self.knots
            )
            gr[:] = 0


def make_vehicle(
    cycle: str | Cycle = "hudds",
    params: PlantParams | None = None,
    *,
    n: int = 1,
    grade: GradeProfile | None = None,
    **fields: float,
) -> KernelVehicle:
    """Reset ``n`` vehicles, then overwrite state ``fields`` (e.g. speed_mps, gear)."""
    cyc = load_cycle(cycle) if isinstance(cycle, str) else cycle
    params = PlantParams() if params is None else params
    model = PlantModel.build(params, cyc, grade=grade, terminate_on_collision=False)
    state = np.zeros(n, dtype=STATE_DTYPE)
    knots = make_lead_knots(None, n, cyc.duration_s, params.lead)
    reset_kernel(
        state,
        np.arange(n, dtype=np.int64),
        model.record,
        model.tables,
        knots,
        np.zeros((n, 4)),
        np.zeros((n, 3), dtype=bool),
    )
    for key, value in fields.items():
        state[key] = value
    if "gear" in fields and "target_gear" not in fields:
        state["target_gear"] = fields["gear"]
    return KernelVehicle(model, state, knots)


def constant_cycle(speed_mps: float, duration_s: float = 600.0) -> Cycle:
    """A lead that drives at a constant speed (starting there)."""
    t = np.array([0.0, duration_s])
    return Cycle(name="constant", time_s=t, speed_mps=np.full(2, speed_mps), source="test")
