"""Everything the kernel needs, assembled once: constants record and read-only tables.

:class:`PlantModel` binds a :class:`~plant_sim.params.PlantParams`, the engine map, a cycle, a
grade profile and the reward configuration into the flat form :mod:`plant_sim.dynamics`
consumes. Both shells (batched env and single-vehicle plant) build one and pass it to the same
kernels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.drivetrain import RAD_S_TO_RPM
from controller.engine_map import (
    GRID_SPEED_STEP_RPM,
    GRID_TORQUE_STEP_NM,
    EngineMap,
    load_engine_map,
)
from plant_sim.cycles import Cycle
from plant_sim.dynamics import PARAM_DTYPE
from plant_sim.params import PlantParams
from plant_sim.reward import RewardConfig
from plant_sim.road import GradeProfile


def _uniform_step(time_s: np.ndarray) -> float:
    """The sample spacing if ``time_s`` is uniform (to 1e-9 s), else 0 (binary search)."""
    steps = np.diff(time_s)
    if (
        steps.size
        and np.all(np.abs(steps - steps[0]) < 1e-9)
        and np.all(np.abs(time_s - np.arange(time_s.size) * steps[0]) < 1e-9)
    ):
        return float(steps[0])
    return 0.0


def _readonly(arr: np.ndarray) -> np.ndarray:
    out = np.ascontiguousarray(arr, dtype=np.float64).copy()
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class PlantModel:
    """Flattened plant: ``record`` (1-element PARAM_DTYPE array) and ``tables`` (arrays)."""

    params: PlantParams
    cycle: Cycle
    grade: GradeProfile
    reward: RewardConfig
    engine_map: EngineMap
    terminate_on_collision: bool
    record: np.ndarray
    tables: tuple

    @classmethod
    def build(
        cls,
        params: PlantParams,
        cycle: Cycle,
        *,
        grade: GradeProfile | None = None,
        reward: RewardConfig | None = None,
        engine_map: EngineMap | None = None,
        terminate_on_collision: bool = True,
        gear_decision_steps: int = 1,
    ) -> PlantModel:
        """Assemble the kernel inputs (cheap; do it once per environment).

        ``gear_decision_steps`` k > 1 masks shift commands except on every k-th control step of
        an episode (steps 0, k, 2k, ...): the gear decision period of a policy
        (``controller.pipeline.ControlPipeline`` applies the same rule on the bus)."""
        if not (isinstance(gear_decision_steps, (int, np.integer)) and gear_decision_steps >= 1):
            raise ValueError(
                f"gear_decision_steps must be an int >= 1, got {gear_decision_steps!r}"
            )
        grade = GradeProfile.flat() if grade is None else grade
        reward = RewardConfig() if reward is None else reward
        emap = load_engine_map() if engine_map is None else engine_map
        vehicle = params.vehicle
        dt = vehicle.drivetrain
        ratios = dt.total_ratios
        torque_max = (
            reward.wheel_torque_max_nm
            if reward.wheel_torque_max_nm is not None
            else float(np.max(emap.full_load_torque_curve_nm) * ratios[0] * dt.driveline_efficiency)
        )
        fuel_max = (
            reward.fuel_rate_max_gps
            if reward.fuel_rate_max_gps is not None
            else emap.max_fuel_rate_gps
        )
        reserve_max = (
            reward.power_reserve_max_w
            if reward.power_reserve_max_w is not None
            else emap.max_power_w()
        )
        record = np.zeros(1, dtype=PARAM_DTYPE)
        rec = record[0]
        values = {
            "physics_dt_s": params.physics_dt_s,
            "substeps": params.substeps,
            "control_period_s": params.control_period_s,
            "shift_duration_s": params.shift_duration_s,
            "min_shift_interval_s": params.min_shift_interval_s,
            "mass_kg": vehicle.mass_kg,
            "gravity_mps2": vehicle.gravity_mps2,
            "rolling_coefficient": vehicle.rolling_resistance_coefficient,
            "air_density_kgpm3": vehicle.air_density_kgpm3,
            "drag_area_m2": vehicle.drag_area_m2,
            "wheel_radius_m": dt.wheel_radius_m,
            "driveline_efficiency": dt.driveline_efficiency,
            "idle_speed_rpm": dt.idle_speed_rpm,
            "max_speed_rpm": dt.max_speed_rpm,
            "governed_no_load_rpm": emap.max_curve_speed_rpm,
            "max_brake_torque_nm": params.max_brake_torque_nm,
            "nominal_mass_kg": vehicle.mass_kg,
            "idm_max_accel_mps2": params.driver.max_accel_mps2,
            "idm_comfortable_decel_mps2": params.driver.comfortable_decel_mps2,
            "idm_accel_exponent": params.driver.accel_exponent,
            "idm_time_headway_s": params.driver.time_headway_s,
            "idm_min_gap_m": params.driver.min_gap_m,
            "idm_desired_speed_mps": params.driver.desired_speed_mps,
            "pedal_accel_full_scale_mps2": params.pedals.accel_full_scale_mps2,
            "pedal_brake_full_scale_mps2": params.pedals.brake_full_scale_mps2,
            "pedal_resolution_pct": params.pedals.resolution_pct,
            "lead_knot_interval_s": params.lead.interval_s,
            "initial_gap_m": params.initial_gap_m,
            "duration_s": cycle.duration_s,
            "cycle_step_s": _uniform_step(cycle.time_s),
            "fuel_speed0_rpm": emap.grid_speed_rpm[0],
            "fuel_speed_step_rpm": GRID_SPEED_STEP_RPM,
            "fuel_torque0_nm": emap.grid_torque_nm[0],
            "fuel_torque_step_nm": GRID_TORQUE_STEP_NM,
            "inv_fuel_speed_step": 1.0 / GRID_SPEED_STEP_RPM,
            "inv_fuel_torque_step": 1.0 / GRID_TORQUE_STEP_NM,
            "inv_wheel_radius": 1.0 / dt.wheel_radius_m,
            "rpm_per_mps_per_ratio": RAD_S_TO_RPM / dt.wheel_radius_m,
            "reward_accel_error_max_mps2": reward.accel_error_max_mps2,
            "reward_wheel_torque_max_nm": torque_max,
            "reward_fuel_rate_max_gps": fuel_max,
            "reward_power_reserve_max_w": reserve_max,
            "w_accel": reward.weights[0],
            "w_torque": reward.weights[1],
            "w_fuel": reward.weights[2],
            "w_shift": reward.weights[3],
            "w_reserve": reward.weights[4],
            "terminate_on_collision": int(bool(terminate_on_collision)),
            "driver_brake_authority": int(bool(params.driver_brake_authority)),
            "gear_decision_steps": int(gear_decision_steps),
        }
        missing = set(PARAM_DTYPE.names) - set(values)
        if missing:  # a new PARAM_DTYPE field must be filled here
            raise RuntimeError(f"PlantModel.build does not set {sorted(missing)}")
        for key, value in values.items():
            rec[key] = value
        tables = (
            _readonly(ratios),
            _readonly(vehicle.effective_mass_table_kg()),
            _readonly(emap.full_load_torque_nm(emap.grid_speed_rpm)),
            _readonly(emap.motoring_torque_nm(emap.grid_speed_rpm)),
            _readonly(emap.fuel_grid_gps),
            _readonly(cycle.time_s),
            _readonly(cycle.speed_mps),
            _readonly(grade.position_m),
            _readonly(grade.grade_rad),
        )
        return cls(
            params=params,
            cycle=cycle,
            grade=grade,
            reward=reward,
            engine_map=emap,
            terminate_on_collision=bool(terminate_on_collision),
            record=record,
            tables=tables,
        )

    @property
    def wheel_torque_max_nm(self) -> float:
        """T_t,max: bound of the wheel-torque action."""
        return float(self.record[0]["reward_wheel_torque_max_nm"])

    @property
    def num_steps(self) -> int:
        """Control steps in one episode (the cycle's duration)."""
        return math.ceil(self.cycle.duration_s / self.params.control_period_s - 1e-9)
