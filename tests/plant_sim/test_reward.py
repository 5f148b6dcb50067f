"""Eq. (7): each component, the weight sets, and the env reward against a recomputation."""

from __future__ import annotations

import numpy as np
import pytest

from controller.engine_map import load_engine_map
from controller.vehicle_spec import VehicleSpec
from plant_sim.env import VecPlantEnv
from plant_sim.reward import (
    WEIGHTS_A,
    WEIGHTS_B,
    RewardConfig,
    RewardError,
    reward,
)

NORMS = {
    "accel_error_max_mps2": 5.0,
    "wheel_torque_max_nm": 50000.0,
    "fuel_rate_max_gps": 10.0,
    "power_reserve_max_w": 200000.0,
}


def _r(weights=WEIGHTS_A, **kw):
    args = {
        "accel_des_mps2": 0.0,
        "accel_next_mps2": 0.0,
        "wheel_torque_nm": 0.0,
        "fuel_rate_next_gps": 0.0,
        "gear": 5,
        "gear_next": 5,
        "power_reserve_max_next_w": 100.0,
        "power_reserve_next_w": 100.0,
    }
    args.update(kw)
    return reward(**{k: np.array([v], float) for k, v in args.items()}, weights=weights, **NORMS)


def test_paper_weight_sets():
    assert WEIGHTS_A == (0.65, 0.095, 0.15, 0.1, 0.005)
    assert WEIGHTS_B == (0.65, 0.055, 0.15, 0.14, 0.005)
    assert RewardConfig.named("b").weights == WEIGHTS_B
    with pytest.raises(RewardError, match="unknown weight set 'C'"):
        RewardConfig.named("C")
    with pytest.raises(RewardError, match="weights"):
        RewardConfig(weights=(1.0, 2.0))


def test_each_component_alone():
    r, terms = _r()
    assert r[0] == 0.0 and all(t[0] == 0.0 for t in terms)
    assert _r(accel_des_mps2=1.0, accel_next_mps2=-1.5)[0][0] == pytest.approx(-0.65 * 2.5 / 5)
    assert _r(wheel_torque_nm=-25000.0)[0][0] == pytest.approx(-0.095 * 0.5)
    assert _r(fuel_rate_next_gps=5.0)[0][0] == pytest.approx(-0.15 * 0.5)
    assert _r(gear_next=6)[0][0] == pytest.approx(-0.1)
    assert _r(weights=WEIGHTS_B, gear_next=4)[0][0] == pytest.approx(-0.14)
    assert _r(power_reserve_max_next_w=150000.0, power_reserve_next_w=50000.0)[0][
        0
    ] == pytest.approx(-0.005 * 0.5)
    # a reserve above the best-gear maximum is not a bonus
    assert _r(power_reserve_max_next_w=1.0, power_reserve_next_w=5.0)[0][0] == 0.0


def test_env_reward_matches_a_recomputation_from_the_state():
    env = VecPlantEnv(2, "hudds", reward="B", terminate_on_collision=False)
    obs, info = env.reset(seed=0)
    spec, emap = VehicleSpec(), load_engine_map()
    rng = np.random.default_rng(0)
    t_max = env.wheel_torque_max_nm
    assert t_max == pytest.approx(1200 * 11.706 * 4.33 * 0.9)
    checked = 0
    for k in range(400):
        torque = rng.uniform(-5000, 15000, 2)
        if k % 10 == 0:
            torque[0] = 2 * t_max  # clipped to the action bound
        gear = np.where(info["gear_mask"][:, 2] & (rng.random(2) < 0.1), 1, 0)
        prev = obs.copy()
        obs, rew, _term, _trunc, info = env.step((torque, gear))
        st = env.state
        terms = info["reward_terms"]
        np.testing.assert_allclose(rew, -(terms @ np.array(WEIGHTS_B)), rtol=1e-12)
        np.testing.assert_allclose(terms[:, 0], np.abs(prev[:, 2] - obs[:, 1]) / 5.0)
        np.testing.assert_allclose(terms[:, 1], np.minimum(np.abs(torque), t_max) / t_max)
        np.testing.assert_allclose(terms[:, 2], st["fuel_rate_gps"] / emap.max_fuel_rate_gps)
        np.testing.assert_array_equal(terms[:, 3], np.abs(obs[:, 3] - prev[:, 3]))
        # power reserve: best full-load power at this speed vs. what is left at the operating point
        for i in range(2):
            v = st["speed_mps"][i]
            n_g = spec.drivetrain.engine_speed_rpm(v, np.arange(1, 11))
            band = (n_g >= 600) & (n_g <= 2500)
            p_max = (
                np.max(emap.full_load_torque_nm(n_g[band]) * n_g[band] / 9.549296585513721)
                if band.any()
                else 600.0 * 600.0 / 9.549296585513721
            )
            n = st["engine_speed_rpm"][i]
            if st["clutch_state"][i] == 0:
                p_r = 0.0
            else:
                p_r = (emap.full_load_torque_nm(n) - max(st["engine_torque_nm"][i], 0)) * n
                p_r /= 9.549296585513721
            expected = max(p_max - p_r, 0.0) / emap.max_power_w()
            assert terms[i, 4] == pytest.approx(expected, rel=1e-6, abs=1e-9)
            checked += 1
    assert checked == 800
