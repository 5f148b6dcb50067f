"""Run metrics: unit conversions, trace vs accumulators, JSON form, operating points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.baseline import BaselineController
from controller.engine_map import DIESEL_DENSITY_KG_PER_L, load_engine_map
from plant_sim.metrics import (
    JSON_KEYS,
    fuel_economy,
    metrics_from_accumulators,
    metrics_from_trace,
    operating_points,
    speed_torque_histogram,
)
from plant_sim.rollout import run_policy


def test_fuel_economy_units():
    one_gallon_kg = 3.785411784 * DIESEL_DENSITY_KG_PER_L
    mpg, l100 = fuel_economy(one_gallon_kg, 1609.344)
    assert mpg == pytest.approx(1.0)
    assert l100 == pytest.approx(3.785411784 / 1.609344 * 100)
    mpg, l100 = fuel_economy(2.0, 10_000.0)
    assert mpg * l100 == pytest.approx(235.214583, rel=1e-6)
    assert fuel_economy(0.0, 100.0)[0] == math.inf
    assert fuel_economy(1.0, 0.0)[1] == math.inf


def test_json_dict_has_the_keys_and_nulls_for_infinities():
    m = metrics_from_accumulators(0.0, 0.0, 0.0, 0, 0, 0, 0, 2.0, 0.0)
    d = m.to_json_dict()
    assert set(JSON_KEYS) <= set(d)
    assert d["mpg"] is None and d["l_per_100km"] is None and d["accel_rmse"] is None


def test_trace_recomputation_equals_the_kernel_accumulators():
    result = run_policy(BaselineController(), "nycc")
    again = metrics_from_trace(result.trace, 0.1, initial_gap_m=2.0)
    m = result.metrics
    for key in ("fuel_kg", "accel_rmse", "distance_km", "mpg", "min_gap_m"):
        assert getattr(again, key) == pytest.approx(getattr(m, key), rel=1e-9), key
    for key in ("shifts", "shift_overrides", "collisions", "steps"):
        assert getattr(again, key) == getattr(m, key), key
    assert m.duration_s == 598.0 and m.steps == 5980
    assert m.shifts > 20  # stop-and-go city driving


def test_operating_points_and_histogram():
    emap = load_engine_map()
    n = np.array([600.0, 600.0, 1200.0, 1600.0])
    t = np.array([0.0, -50.0, 600.0, 1200.0])
    f = emap.fuel_rate_gps(n, t)
    ops = operating_points(n, t, f, emap)
    assert ops["idle_share"] == 0.5 and ops["load_share"] == 0.5
    assert ops["overrun_share"] == 0.25
    work_kwh = (600 * 1200 + 1200 * 1600) * 2 * np.pi / 60 / 1000 / 3600
    assert ops["bsfc_g_per_kwh"] == pytest.approx((f[2] + f[3]) / work_kwh)
    hist, se, te = speed_torque_histogram(n, t)
    assert hist.sum() == pytest.approx(1.0) and hist.shape == (se.size - 1, te.size - 1)
