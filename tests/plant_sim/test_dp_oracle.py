"""DP-optimal gear schedule: the recursion against brute force, and the closed-loop replay."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controller.baseline import BaselineController, evaluate_gears
from controller.drivetrain import shift_feasibility
from controller.engine_map import load_engine_map
from controller.vehicle_spec import VehicleSpec
from plant_sim.cycles import load_cycle
from plant_sim.dp import DpError, optimal_gear_schedule
from plant_sim.params import PlantParams
from plant_sim.rollout import plan_dp, run_dp, run_policy

SPEC = VehicleSpec()
EMAP = load_engine_map()


def _stage(v, a):
    gears = np.broadcast_to(np.arange(1, 11), (v.size, 10))
    opt = evaluate_gears(v, a, np.zeros_like(v), gears, SPEC, EMAP)
    short = opt.shortfall_wheel_torque_nm
    cost = (opt.fuel_rate_gps + np.where(short > 0, 1000.0 + short, 0.0)) * 0.1
    return np.where(opt.overspeed, np.inf, cost)


def _brute_force(v, a, g0, lock_steps, shift_cost):
    stage = _stage(v, a)
    dt = SPEC.drivetrain
    best = np.inf
    for seq in itertools.product((-1, 0, 1), repeat=v.size):
        g, k, cost = g0, 0, 0.0
        for t, u in enumerate(seq):
            if u != 0:
                down, up = shift_feasibility(
                    v[t], g, k > 0, dt.total_ratios, dt.wheel_radius_m, 600.0, 2500.0
                )
                if not (down if u < 0 else up):
                    cost = np.inf
                    break
                g += u
                cost += shift_cost
                k = lock_steps - 1
            else:
                k = max(k - 1, 0)
            cost += stage[t, g - 1]
        best = min(best, cost)
    return best


@pytest.mark.parametrize(("g0", "lockout_s"), [(6, 0.1), (6, 0.25), (3, 0.1)])
def test_dp_equals_brute_force(g0, lockout_s):
    v = np.array([8.0, 8.5, 9.0, 8.0, 7.0, 7.5, 8.0])
    a = np.array([0.5, 0.2, -0.5, 1.0, 0.0, 0.3, -1.0])
    sched = optimal_gear_schedule(
        v,
        a,
        np.zeros_like(v),
        control_period_s=0.1,
        lockout_s=lockout_s,
        spec=SPEC,
        engine_map=EMAP,
        shift_cost_g=0.01,
        initial_gear=g0,
    )
    lock_steps = max(int(np.ceil(lockout_s / 0.1 - 1e-9)), 1)
    assert sched.total_cost == pytest.approx(_brute_force(v, a, g0, lock_steps, 0.01), rel=1e-12)
    # the forward plan realises the optimum
    stage = _stage(v, a)
    plan_cost = stage[np.arange(v.size), sched.gear - 1].sum() + 0.01 * sched.planned_shifts
    assert plan_cost == pytest.approx(sched.total_cost, rel=1e-12)


def test_plan_beats_the_baselines_own_gears_on_its_demand():
    params = PlantParams()
    sched, base = plan_dp(load_cycle("nycc"), params)
    tr = base.trace
    v = np.concatenate([[0.0], tr["speed_mps"][:-1]])
    stage = _stage(v, tr["accel_des_prev_mps2"])
    base_cost = stage[np.arange(v.size), tr["selected_gear"].astype(int) - 1].sum()
    base_cost += 0.5 * base.metrics.shifts
    assert sched.total_cost <= base_cost + 1e-9


def test_closed_loop_replay_is_safe_and_comparable():
    base = run_policy(BaselineController(), "nycc", record_trace=False).metrics
    dp = run_dp("nycc", record_trace=False)
    assert dp.controller == "dp"
    assert dp.metrics.collisions == 0
    assert dp.metrics.mpg == pytest.approx(base.mpg, rel=0.05)
    assert dp.extras["dp_planned_shifts"] > 0


def test_inputs_are_checked():
    with pytest.raises(DpError, match="equal 1-D arrays"):
        optimal_gear_schedule(
            np.zeros(3),
            np.zeros(2),
            np.zeros(3),
            control_period_s=0.1,
            lockout_s=1.0,
            spec=SPEC,
            engine_map=EMAP,
        )
