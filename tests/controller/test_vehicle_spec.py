"""Table 1 vehicle parameters, effective mass and road load."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.engine_map import load_engine_map
from controller.vehicle_spec import VehicleSpec, VehicleSpecError


def test_table_1_defaults():
    spec = VehicleSpec()
    assert (spec.mass_kg, spec.frontal_area_m2, spec.drag_coefficient) == (9070.0, 7.71, 0.8)
    assert (spec.wheel_radius_m, spec.rolling_resistance_coefficient) == (0.498, 0.015)
    assert spec.engine_inertia_kgm2 == load_engine_map().inertia_kgm2


def test_effective_mass_includes_engine_only_with_the_clutch_closed():
    spec = VehicleSpec()
    table = spec.effective_mass_table_kg()
    base = 9070.0 + 89.4 / 0.498**2
    np.testing.assert_allclose(table[:, 0], base)
    i1 = 11.706 * 4.33
    assert table[0, 1] == pytest.approx(base + 3.789 * (i1 / 0.498) ** 2)
    assert table[0, 1] > 5 * table[0, 0]  # first gear: the engine dominates
    assert table[9, 1] - base == pytest.approx(3.789 * (0.74 * 4.33 / 0.498) ** 2)
    assert spec.effective_mass_kg(np.array([1, 1]), np.array([False, True])).tolist() == [
        table[0, 0],
        table[0, 1],
    ]


def test_road_load_terms():
    spec = VehicleSpec()
    w = 9070.0 * 9.81
    assert spec.road_load_force_n(0.0) == pytest.approx(w * 0.015)
    assert spec.road_load_force_n(0.0, rolling=False) == 0.0
    assert spec.road_load_force_n(20.0, rolling=False) == pytest.approx(
        0.5 * 1.2 * 0.8 * 7.71 * 400
    )
    psi = math.atan(0.05)
    assert spec.road_load_force_n(0.0, psi) == pytest.approx(
        w * 0.015 * math.cos(psi) + w * math.sin(psi)
    )


def test_validation_names_the_field():
    with pytest.raises(VehicleSpecError, match="mass_kg"):
        VehicleSpec(mass_kg=0.0)
    with pytest.raises(VehicleSpecError, match="wheel_inertia_kgm2"):
        VehicleSpec(wheel_inertia_kgm2=-1.0)
