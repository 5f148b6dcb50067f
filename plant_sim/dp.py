"""DP-optimal gear schedule for a given demand trace: what shifting alone could save.

Given the demand of a run — road speed V_t, the driver's A_des,t and the grade at each control
step, usually recorded from a baseline run — deterministic dynamic programming finds the gear
sequence that minimises

    sum_t mdot_f(g_t | V_t, A_des,t) * dt  +  shift_cost_g * (number of shifts)

under the vehicle's own constraints: one gear at a time, the feasibility rule of
``controller.drivetrain.shift_feasibility`` at V_t, no engine overspeed while engaged, and the
gearbox's lock-out (``shift_duration_s + min_shift_interval_s``) between shift starts. A gear that
cannot deliver the demand costs ``undeliverable_penalty_gps`` per second plus its shortfall, as in
the baseline. The DP state is (gear, remaining lock-out steps).

It is an oracle, not a controller: it knows the whole future demand. It also ignores what a shift
does to the trajectory (the torque interruption, the speed lost during it); the closed-loop
:class:`DpGearPolicy` replays its decisions in the real plant, where those effects count. Without
a shift cost the plan would shift whenever it saves milligrams; ``shift_cost_g`` stands for the
fuel the interruption costs afterwards (the default, 0.5 g, is the fuel of re-accelerating a
stalled ~0.1 m/s at 9 t, roughly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.baseline import baseline_wheel_torque_nm, evaluate_gears
from controller.drivetrain import shift_feasibility
from controller.engine_map import EngineMap
from controller.policy_api import OBS_GEAR, VehicleSignals
from controller.vehicle_spec import VehicleSpec


class DpError(ValueError):
    """Inconsistent inputs to the DP."""


@dataclass(frozen=True, eq=False)
class DpSchedule:
    """Result of :func:`optimal_gear_schedule`."""

    gear: np.ndarray
    """Gear in effect during each step ``[T]`` along the optimal plan from the initial gear."""
    decision: np.ndarray
    """``[T, G]`` int8: optimal command at step t in gear g when a shift is allowed."""
    planned_fuel_g: float
    """Fuel of the optimal plan under the DP's model (no shift dynamics)."""
    planned_shifts: int
    """Shifts in the optimal plan."""
    total_cost: float
    """Objective value of the plan (g)."""


def optimal_gear_schedule(
    speed_mps: np.ndarray,
    accel_des_mps2: np.ndarray,
    grade_rad: np.ndarray,
    *,
    control_period_s: float,
    lockout_s: float,
    spec: VehicleSpec,
    engine_map: EngineMap,
    shift_cost_g: float = 0.5,
    undeliverable_penalty_gps: float = 1000.0,
    initial_gear: int = 1,
) -> DpSchedule:
    """Backward DP over ``T`` steps and ``G`` gears (see the module docstring)."""
    v = np.asarray(speed_mps, np.float64)
    a = np.asarray(accel_des_mps2, np.float64)
    psi = np.asarray(grade_rad, np.float64)
    if not (v.shape == a.shape == psi.shape and v.ndim == 1 and v.size > 0):
        raise DpError(f"speed, accel and grade must be equal 1-D arrays: {v.shape} {a.shape}")
    if shift_cost_g < 0 or control_period_s <= 0 or lockout_s < 0:
        raise DpError("shift_cost_g, lockout_s must be >= 0 and control_period_s > 0")
    dtr = spec.drivetrain
    n_t, n_g = v.size, dtr.num_gears
    if not 1 <= initial_gear <= n_g:
        raise DpError(f"initial_gear must be in 1..{n_g}, got {initial_gear}")
    lock_steps = max(math.ceil(lockout_s / control_period_s - 1e-9), 1)

    gears = np.broadcast_to(np.arange(1, n_g + 1), (n_t, n_g))
    option = evaluate_gears(v, a, psi, gears, spec, engine_map)
    short = option.shortfall_wheel_torque_nm
    stage = (
        option.fuel_rate_gps + np.where(short > 0, undeliverable_penalty_gps + short, 0.0)
    ) * control_period_s
    stage = np.where(option.overspeed, np.inf, stage)  # [T, G]
    g_idx = np.arange(1, n_g + 1)
    down_ok, up_ok = shift_feasibility(
        v[:, None],
        g_idx[None, :],
        np.zeros((n_t, n_g), dtype=bool),
        dtr.total_ratios,
        dtr.wheel_radius_m,
        dtr.idle_speed_rpm,
        dtr.max_speed_rpm,
    )

    # value[g, k]: cost-to-go at the start of step t in gear g with k lock steps left.
    value = np.zeros((n_g, lock_steps))
    decision = np.zeros((n_t, n_g), dtype=np.int8)
    hold_next = np.concatenate([[0], np.arange(lock_steps - 1)])  # k -> max(k - 1, 0)
    for t in range(n_t - 1, -1, -1):
        c = stage[t]
        hold = c[:, None] + value[:, hold_next]  # [G, K]
        after_shift = value[:, lock_steps - 1]  # next lock state after a shift
        up = np.full(n_g, np.inf)
        down = np.full(n_g, np.inf)
        up[:-1] = c[1:] + shift_cost_g + after_shift[1:]
        down[1:] = c[:-1] + shift_cost_g + after_shift[:-1]
        up = np.where(up_ok[t], up, np.inf)
        down = np.where(down_ok[t], down, np.inf)
        choices = np.stack([hold[:, 0], down, up])  # hold first: ties hold
        best = np.argmin(choices, axis=0)
        decision[t] = np.array([0, -1, 1], dtype=np.int8)[best]
        new_value = hold.copy()
        new_value[:, 0] = choices[best, np.arange(n_g)]
        value = new_value

    # forward pass from the initial gear
    plan = np.empty(n_t, dtype=np.int64)
    g, k = initial_gear, 0
    fuel_g = 0.0
    shifts = 0
    for t in range(n_t):
        u = int(decision[t, g - 1]) if k == 0 else 0
        if u != 0:
            g += u
            shifts += 1
            k = lock_steps - 1
        else:
            k = max(k - 1, 0)
        plan[t] = g
        fuel_g += float(option.fuel_rate_gps[t, g - 1]) * control_period_s
    return DpSchedule(
        gear=plan,
        decision=decision,
        planned_fuel_g=fuel_g,
        planned_shifts=shifts,
        total_cost=float(value[initial_gear - 1, 0]),
    )


@dataclass
class DpGearPolicy:
    """Closed-loop replay of a :class:`DpSchedule`: baseline torque, DP shift decisions.

    At step t in gear g the policy sends the DP's decision for (t, g) when the vehicle allows a
    shift, and hold otherwise; off the planned path it still acts optimally for the trace.
    """

    schedule: DpSchedule
    spec: VehicleSpec
    name: str = "dp"

    def __post_init__(self) -> None:
        self._t = 0

    def reset(self, num_vehicles: int) -> None:
        """Start again at step 0 (one vehicle)."""
        if num_vehicles != 1:
            raise DpError("a DP schedule drives exactly one vehicle")
        self._t = 0

    def act(
        self, obs: np.ndarray, gear_mask: np.ndarray, signals: VehicleSignals
    ) -> tuple[np.ndarray, np.ndarray]:
        """Baseline torque and the DP's shift command for this step."""
        obs = np.asarray(obs, np.float64)
        gear = np.rint(obs[:, OBS_GEAR]).astype(np.int64)
        torque = baseline_wheel_torque_nm(
            obs[:, 2], obs[:, 0], gear, signals.clutch_engaged, signals.grade_rad, self.spec
        )
        t = min(self._t, self.schedule.decision.shape[0] - 1)
        self._t += 1
        u = int(self.schedule.decision[t, gear[0] - 1])
        if not gear_mask[0, u + 1]:
            u = 0
        return torque, np.array([u], dtype=np.int8)
