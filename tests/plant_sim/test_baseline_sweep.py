"""The baseline's q_c family in one batch (plant_sim.baseline_sweep) and the ceiling helpers."""

from __future__ import annotations

import math

import pytest

from controller.baseline import BaselineConfig, BaselineConfigError, BaselineController
from controller.engine_map import load_engine_map
from plant_sim.baseline_sweep import run_shift_cost_sweep
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.fuel_budget import (
    best_bsfc,
    fuel_budget,
    headroom_share_pct,
    same_motion_ceiling,
    same_motion_ceiling_of_run,
)
from plant_sim.metrics import metrics_from_accumulators
from plant_sim.params import PlantParams
from plant_sim.rollout import run_policy


def _slice(seconds: float = 60.0) -> Cycle:
    full = load_cycle("ftp_hudds")
    keep = full.time_s <= seconds
    return Cycle("ftp_60s", full.time_s[keep], full.speed_mps[keep], source="slice of ftp_hudds")


def test_each_truck_of_the_batch_is_the_single_truck_baseline_run():
    params = PlantParams()
    cyc = _slice()
    costs = (0.0, 0.08, 0.64)
    points = run_shift_cost_sweep(cyc, params, costs)
    assert [p.shift_cost_gps for p in points] == list(costs)
    for p in points:
        config = BaselineConfig(shift_cost_gps=p.shift_cost_gps)
        baseline = BaselineController(spec=params.vehicle, config=config)
        ref = run_policy(baseline, cyc, params, record_trace=False).metrics
        assert p.metrics.fuel_kg == ref.fuel_kg
        assert p.metrics.shifts == ref.shifts
        assert p.metrics.accel_rmse == ref.accel_rmse
    assert points[0].metrics.shifts > points[-1].metrics.shifts  # q_c does cost shifts


def test_a_bad_shift_cost_is_refused_before_any_run():
    with pytest.raises(BaselineConfigError, match=r"-0\.1"):
        run_shift_cost_sweep(_slice(), PlantParams(), (0.08, -0.1))
    with pytest.raises(ValueError, match="at least one"):
        run_shift_cost_sweep(_slice(), PlantParams(), ())


def test_ceiling_mpg_is_the_ceiling_fuel_over_the_baseline_distance():
    params = PlantParams()
    res = run_policy(BaselineController(spec=params.vehicle), _slice(), params)
    emap = load_engine_map()
    ceil = same_motion_ceiling_of_run(
        res.trace, res.metrics.mpg, params.control_period_s, params.vehicle.wheel_radius_m, emap
    )
    budget = fuel_budget(res.trace, params.control_period_s, params.vehicle.wheel_radius_m)
    fuel_g = same_motion_ceiling(budget, best_bsfc(emap)[0])
    m = res.metrics
    at_ceiling = metrics_from_accumulators(
        fuel_g, m.distance_km * 1000.0, 0.0, m.steps, 0, 0, 0, math.inf, m.duration_s
    )
    assert ceil.fuel_g == pytest.approx(fuel_g)
    assert ceil.mpg == pytest.approx(at_ceiling.mpg, rel=1e-9)
    assert ceil.mpg > m.mpg
    assert ceil.gain_pct == pytest.approx(100.0 * (ceil.mpg / m.mpg - 1.0))


def test_headroom_share():
    assert headroom_share_pct(9.1, 9.0, 10.0) == pytest.approx(10.0)
    assert headroom_share_pct(9.0, 9.0, 10.0) == 0.0
    assert headroom_share_pct(8.9, 9.0, 10.0) == pytest.approx(-10.0)
    assert headroom_share_pct(10.0, 9.0, 10.0) == pytest.approx(100.0)
    assert math.isnan(headroom_share_pct(9.1, 9.0, 9.0))  # no headroom: no share
    assert math.isnan(headroom_share_pct(math.nan, 9.0, 10.0))
