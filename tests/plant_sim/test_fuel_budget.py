"""Fuel budget of a run and the same-motion ceiling (plant_sim.fuel_budget)."""

import math

import numpy as np
import pytest

from controller.baseline import BaselineController
from controller.engine_map import load_engine_map
from plant_sim.fuel_budget import best_bsfc, fuel_budget, same_motion_ceiling
from plant_sim.params import PlantParams
from plant_sim.rollout import run_policy


def _trace():
    # 4 periods of 0.5 s: stopped idling, loaded, overrun with brakes, idling through a shift
    return {
        "fuel_rate_gps": np.array([0.2, 3.0, 0.0, 0.3]),
        "engine_speed_rpm": np.array([600.0, 1500.0, 1200.0, 800.0]),
        "engine_torque_nm": np.array([0.0, 500.0, -100.0, 0.0]),
        "speed_mps": np.array([0.0, 10.0, 8.0, 6.0]),
        "brake_torque_nm": np.array([0.0, 0.0, -2000.0, 0.0]),
    }


def test_budget_splits_every_gram_and_counts_work_and_brake_energy():
    b = fuel_budget(_trace(), 0.5, wheel_radius_m=0.5)
    assert b.total_fuel_g == pytest.approx(1.75)
    assert b.standstill_fuel_g == pytest.approx(0.1)
    assert b.load_fuel_g == pytest.approx(1.5)
    assert b.other_moving_fuel_g == pytest.approx(0.15)
    assert b.standstill_fuel_g + b.load_fuel_g + b.other_moving_fuel_g == pytest.approx(
        b.total_fuel_g
    )
    work = 500.0 * 1500.0 * 2 * math.pi / 60.0 * 0.5 / 3.6e6
    assert b.positive_work_kwh == pytest.approx(work)
    assert b.load_bsfc_g_per_kwh == pytest.approx(1.5 / work)
    assert b.brake_energy_kwh == pytest.approx(2000.0 / 0.5 * 8.0 * 0.5 / 3.6e6)


def test_best_bsfc_is_no_worse_than_any_sampled_point():
    emap = load_engine_map()
    g, rpm, nm = best_bsfc(emap)
    rng = np.random.default_rng(0)
    s = rng.uniform(emap.idle_speed_rpm, emap.max_curve_speed_rpm, 2000)
    t = rng.uniform(0.05, 1.0, 2000) * emap.full_load_torque_nm(s)
    assert np.nanmin(emap.bsfc_g_per_kwh(s, t)) >= g - 0.5
    assert float(emap.bsfc_g_per_kwh(rpm, nm)) == pytest.approx(g)


def test_baseline_lies_below_its_same_motion_ceiling():
    params = PlantParams()
    res = run_policy(BaselineController(spec=params.vehicle), "wltc3", params)
    b = fuel_budget(res.trace, params.control_period_s, params.vehicle.wheel_radius_m)
    assert b.total_fuel_g == pytest.approx(res.metrics.fuel_kg * 1000.0, rel=1e-6)
    g, _, _ = best_bsfc(load_engine_map())
    ceiling = same_motion_ceiling(b, g)
    assert b.standstill_fuel_g < ceiling < b.total_fuel_g
    assert b.load_bsfc_g_per_kwh > g
