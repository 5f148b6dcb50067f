"""Run a policy over a whole cycle in process, record what happened, and build named policies.

``run_policy`` is what ``ecoshift evaluate`` does per cycle: one vehicle, no lead randomisation,
collisions counted (the run drives on), a per-step trace recorded for the operating points and
for plots. ``make_policy`` maps a ``--controller`` value to a
:class:`controller.policy_api.PowertrainPolicy`; the controller issue registers ONNX policy
files in :data:`POLICY_FILE_LOADERS`.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.baseline import BaselineConfig, BaselineController
from controller.policy_api import PowertrainPolicy
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.dp import DpGearPolicy, DpSchedule, optimal_gear_schedule
from plant_sim.env import VecPlantEnv
from plant_sim.metrics import RunMetrics, metrics_from_state, operating_points
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile

#: Per-step trace columns recorded by :func:`run_policy` (state after the step, except
#: ``accel_des_prev_mps2`` and the commands, which belong to the step's start).
TRACE_FIELDS = (
    "time_s",
    "position_m",
    "speed_mps",
    "accel_mps2",
    "accel_des_prev_mps2",
    "accel_des_mps2",
    "selected_gear",
    "gear",
    "engine_speed_rpm",
    "engine_torque_nm",
    "fuel_rate_gps",
    "brake_torque_nm",
    "wheel_torque_cmd_nm",
    "gear_cmd",
    "shift_overridden",
    "gap_m",
    "lead_speed_mps",
    "grade_rad",
)
_STATE_COLUMNS = {
    "time_s": "time_s",
    "position_m": "position_m",
    "speed_mps": "speed_mps",
    "accel_mps2": "accel_mps2",
    "accel_des_mps2": "accel_des_mps2",
    "selected_gear": "target_gear",
    "gear": "gear",
    "engine_speed_rpm": "engine_speed_rpm",
    "engine_torque_nm": "engine_torque_nm",
    "fuel_rate_gps": "fuel_rate_gps",
    "brake_torque_nm": "brake_torque_nm",
    "shift_overridden": "shift_overridden",
    "gap_m": "gap_m",
    "lead_speed_mps": "lead_speed_mps",
    "grade_rad": "grade_rad",
}


class PolicyError(ValueError):
    """Unknown controller name or unusable policy file."""


@dataclass
class RunResult:
    """One policy on one cycle."""

    cycle: str
    controller: str
    metrics: RunMetrics
    trace: dict[str, np.ndarray] | None
    operating_points: dict[str, float] = field(default_factory=dict)
    extras: dict[str, float] = field(default_factory=dict)
    wall_time_s: float = 0.0


def run_policy(
    policy: PowertrainPolicy,
    cycle: str | Cycle,
    params: PlantParams | None = None,
    *,
    grade: GradeProfile | None = None,
    record_trace: bool = True,
    gear_decision_steps: int = 1,
) -> RunResult:
    """Drive one vehicle through ``cycle`` with ``policy`` and collect metrics (and a trace).

    ``gear_decision_steps``: the policy's gear decision period in control steps (shifts masked
    in between), as its policy file declares it; 1 = every step."""
    start = time.perf_counter()
    env = VecPlantEnv(
        1,
        cycle,
        params,
        grade=grade,
        terminate_on_collision=False,
        autoreset=False,
        gear_decision_steps=gear_decision_steps,
    )
    steps = env.model.num_steps
    trace = {name: np.zeros(steps) for name in TRACE_FIELDS} if record_trace else None
    policy.reset(1)
    obs, info = env.reset(seed=0)
    state = env.state
    for k in range(steps):
        torque, gear_cmd = policy.act(obs, info["gear_mask"], env.signals())
        accel_des_prev = obs[0, 2]
        obs, _reward, _term, truncated, info = env.step((torque, gear_cmd))
        if trace is not None:
            row = state[0]
            for name, column in _STATE_COLUMNS.items():
                trace[name][k] = row[column]
            trace["accel_des_prev_mps2"][k] = accel_des_prev
            trace["wheel_torque_cmd_nm"][k] = float(np.asarray(torque).reshape(-1)[0])
            trace["gear_cmd"][k] = float(np.asarray(gear_cmd).reshape(-1)[0])
        if truncated[0]:
            if trace is not None and k + 1 < steps:
                trace = {name: col[: k + 1] for name, col in trace.items()}
            break
    metrics = metrics_from_state(env.state[0])
    ops = (
        operating_points(
            trace["engine_speed_rpm"],
            trace["engine_torque_nm"],
            trace["fuel_rate_gps"],
            env.model.engine_map,
        )
        if trace is not None
        else {}
    )
    name = env.cycle.name
    return RunResult(
        cycle=name,
        controller=policy.name,
        metrics=metrics,
        trace=trace,
        operating_points=ops,
        wall_time_s=time.perf_counter() - start,
    )


# ------------------------------------------------------------------------- policy registry
#: ``--controller`` values ending in a suffix here are policy files, loaded by the registered
#: ``(path, params) -> PowertrainPolicy``, given as a callable or as a lazily imported
#: ``"module:function"`` string (so registering needs no import). The controller issue adds
#: ``".onnx"``.
POLICY_FILE_LOADERS: dict[str, Callable[[Path, PlantParams], PowertrainPolicy] | str] = {}
BUILTIN_CONTROLLERS = ("baseline", "dp")


def _resolve_loader(
    loader: Callable[[Path, PlantParams], PowertrainPolicy] | str,
) -> Callable[[Path, PlantParams], PowertrainPolicy]:
    if callable(loader):
        return loader
    module_name, _, func_name = loader.partition(":")
    return getattr(importlib.import_module(module_name), func_name)


def make_policy(name: str, params: PlantParams) -> PowertrainPolicy:
    """A cycle-independent policy by ``--controller`` value (``baseline`` or a policy file)."""
    if name == "baseline":
        return BaselineController(spec=params.vehicle)
    path = Path(name)
    loader = POLICY_FILE_LOADERS.get(path.suffix.lower())
    if loader is not None:
        if not path.is_file():
            raise PolicyError(f"{path}: no such policy file")
        return _resolve_loader(loader)(path, params)
    known = list(BUILTIN_CONTROLLERS) + [f"PATH{s}" for s in sorted(POLICY_FILE_LOADERS)]
    raise PolicyError(f"unknown controller {name!r}; choose from {', '.join(known)}")


def plan_dp(
    cycle: Cycle,
    params: PlantParams,
    *,
    grade: GradeProfile | None = None,
    baseline_config: BaselineConfig | None = None,
    shift_cost_g: float = 0.5,
) -> tuple[DpSchedule, RunResult]:
    """Run the baseline to get the demand trace, then solve the DP on it."""
    baseline = BaselineController(
        spec=params.vehicle,
        config=BaselineConfig() if baseline_config is None else baseline_config,
    )
    base_run = run_policy(baseline, cycle, params, grade=grade, record_trace=True)
    tr = base_run.trace
    assert tr is not None
    # Decision-time demand: the state before each step (speed and grade after step k-1).
    speed = np.concatenate([[0.0], tr["speed_mps"][:-1]])
    grade_trace = np.concatenate([[tr["grade_rad"][0]], tr["grade_rad"][:-1]])
    schedule = optimal_gear_schedule(
        speed,
        tr["accel_des_prev_mps2"],
        grade_trace,
        control_period_s=params.control_period_s,
        lockout_s=params.shift_duration_s + params.min_shift_interval_s,
        spec=params.vehicle,
        engine_map=baseline.engine_map,
        shift_cost_g=shift_cost_g,
        undeliverable_penalty_gps=baseline.config.undeliverable_penalty_gps,
    )
    return schedule, base_run


def run_dp(
    cycle: str | Cycle,
    params: PlantParams | None = None,
    *,
    grade: GradeProfile | None = None,
    shift_cost_g: float = 0.5,
    record_trace: bool = True,
) -> RunResult:
    """``--controller dp``: plan on the baseline's demand, replay closed loop, report that run."""
    params = PlantParams() if params is None else params
    cyc = load_cycle(cycle) if isinstance(cycle, str) else cycle
    schedule, base_run = plan_dp(cyc, params, grade=grade, shift_cost_g=shift_cost_g)
    result = run_policy(
        DpGearPolicy(schedule, params.vehicle), cyc, params, grade=grade, record_trace=record_trace
    )
    result.extras = {
        "dp_planned_fuel_kg": schedule.planned_fuel_g / 1000.0,
        "dp_planned_shifts": float(schedule.planned_shifts),
        "baseline_fuel_kg": base_run.metrics.fuel_kg,
    }
    result.wall_time_s += base_run.wall_time_s
    return result
