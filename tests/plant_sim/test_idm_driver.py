"""IDM driver (eq. 9), the lead vehicle and its seeded randomisation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.baseline import BaselineController
from plant_sim.cycles import Cycle
from plant_sim.driver import idm_accel_params, make_lead_knots
from plant_sim.env import VecPlantEnv
from plant_sim.params import DriverParams, LeadRandomization, ParamsError
from plant_sim.rollout import run_policy

DRIVER = DriverParams()


def test_table_1_values():
    assert (DRIVER.max_accel_mps2, DRIVER.comfortable_decel_mps2) == (2.0, 3.0)
    assert (DRIVER.accel_exponent, DRIVER.time_headway_s) == (4.0, 3.0)
    assert DRIVER.min_gap_m == 2.0


def test_free_road_term():
    a = idm_accel_params(np.array([15.0]), np.array([15.0]), np.array([1e6]), DRIVER)
    assert a[0] == pytest.approx(2.0 * (1 - (15.0 / 30.0) ** 4), rel=1e-6)


def test_standstill_at_the_jam_gap_is_an_equilibrium():
    a = idm_accel_params(np.zeros(1), np.zeros(1), np.array([2.0]), DRIVER)
    assert a[0] == pytest.approx(0.0, abs=1e-12)


def test_interaction_term_and_closing_in():
    v, gap = 20.0, 40.0
    s_star = 2.0 + v * 3.0 + v * 5.0 / (2 * math.sqrt(6.0))
    a = idm_accel_params(np.array([v]), np.array([v - 5.0]), np.array([gap]), DRIVER)
    assert a[0] == pytest.approx(2.0 * (1 - (v / 30.0) ** 4 - (s_star / gap) ** 2))
    assert a[0] < -3.0  # closing fast on a short gap: harder than comfortable


def test_lead_knots_are_seeded_and_bounded():
    lead = LeadRandomization()
    a = make_lead_knots(np.random.default_rng(1), 4, 2935.0, lead)
    b = make_lead_knots(np.random.default_rng(1), 4, 2935.0, lead)
    c = make_lead_knots(np.random.default_rng(2), 4, 2935.0, lead)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (4, math.ceil(2935 / 60) + 2)
    assert np.all((a >= 0.9) & (a <= 1.1))
    assert np.all(make_lead_knots(None, 2, 100.0, lead) == 1.0)
    with pytest.raises(ParamsError, match="amplitude"):
        LeadRandomization(amplitude=1.5)


def test_lead_drives_the_cycle_and_randomisation_changes_it_continuously():
    plain = VecPlantEnv(1, "hudds")
    rand = VecPlantEnv(1, "hudds", randomize_lead=True)
    plain.reset(seed=0)
    rand.reset(seed=0)
    lead_plain, lead_rand = [], []
    for _ in range(3000):  # 300 s: several 60 s knots
        plain.step((np.zeros(1), np.zeros(1, np.int64)))
        rand.step((np.zeros(1), np.zeros(1, np.int64)))
        lead_plain.append(plain.state["lead_speed_mps"][0])
        lead_rand.append(rand.state["lead_speed_mps"][0])
    lp, lr = np.array(lead_plain), np.array(lead_rand)
    cyc = plain.cycle
    np.testing.assert_allclose(lp, np.interp(np.arange(1, 3001) * 0.1, cyc.time_s, cyc.speed_mps))
    moving = lp > 1.0
    ratio = lr[moving] / lp[moving]
    assert ratio.min() >= 0.9 - 1e-9 and ratio.max() <= 1.1 + 1e-9
    assert np.ptp(ratio) > 0.02  # it does vary
    assert np.max(np.abs(np.diff(lr))) < 0.6  # continuous: < 6 m/s² at 10 Hz


def stop_and_go_cycle() -> Cycle:
    """0 -> 15 m/s in 10 s, 30 s cruise, a 3 m/s² stop, 20 s wait, twice."""
    t = [0.0, 5.0, 15.0, 45.0, 50.0, 70.0, 80.0, 110.0, 115.0, 135.0]
    v = [0.0, 0.0, 15.0, 15.0, 0.0, 0.0, 15.0, 15.0, 0.0, 0.0]
    return Cycle(name="stop_and_go", time_s=np.array(t), speed_mps=np.array(v), source="test")


def test_driver_and_baseline_stay_behind_a_hard_stopping_lead():
    result = run_policy(BaselineController(), stop_and_go_cycle())
    m = result.metrics
    assert m.collisions == 0
    assert m.min_gap_m > 1.0
    tr = result.trace
    assert tr["accel_des_prev_mps2"].min() < -1.0  # the driver really braked
    assert tr["speed_mps"][-1] < 0.05  # and came to rest behind the lead
