"""The compiled kernel's scalar lookups equal the controller's vectorised functions."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.engine_map import load_engine_map
from controller.pedals import PedalMap
from plant_sim.cycles import load_cycle
from plant_sim.dynamics import _accel_to_pedals, curve_lookup, fuel_rate, full_load_torque
from plant_sim.model import PlantModel
from plant_sim.params import PlantParams

MODEL = PlantModel.build(PlantParams(), load_cycle("nycc"))
P = MODEL.record[0]
FULL_LOAD, MOTORING, GRID = MODEL.tables[2], MODEL.tables[3], MODEL.tables[4]
EMAP = load_engine_map()


@settings(max_examples=400, deadline=None)
@given(st.floats(400.0, 2800.0), st.floats(-300.0, 1400.0))
def test_fuel_rate_twin(speed, torque):
    expected = float(EMAP.fuel_rate_gps(speed, torque))
    assert abs(fuel_rate(speed, torque, FULL_LOAD, MOTORING, GRID, P) - expected) <= 1e-9


def test_torque_curves_on_the_grid_equal_the_breakpoint_curves():
    speeds = np.linspace(500.0, 2700.0, 997)
    got_fl = np.array([full_load_torque(s, FULL_LOAD, P) for s in speeds])
    got_mot = np.array([curve_lookup(s, MOTORING, P) for s in speeds])
    np.testing.assert_allclose(got_fl, EMAP.full_load_torque_nm(speeds), atol=1e-9)
    np.testing.assert_allclose(got_mot, EMAP.motoring_torque_nm(speeds), atol=1e-9)


@settings(deadline=None)  # the first call compiles; a loaded host made it flaky
@given(st.floats(-20.0, 5.0))
def test_pedal_twin(accel):
    pm = PedalMap()
    acc, brk = _accel_to_pedals(accel, 2.0, 8.0, 0.4)
    exp_acc, exp_brk = pm.to_pedals(accel)
    assert (acc, brk) == (float(exp_acc), float(exp_brk))
