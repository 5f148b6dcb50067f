"""The env applies the supervisor's brake rules to a policy's torque, as the bus chain does."""

from __future__ import annotations

import numpy as np

from controller.actuation import wheel_torque_to_actuators, xbr_accel_to_brake_torque
from controller.baseline import BaselineController
from controller.engine_map import load_engine_map
from plant_sim.env import VecPlantEnv
from plant_sim.params import PlantParams

OFFSET_NM = -20_000.0


def _drive(flag: bool, pedal: str, steps: int = 1500):
    """Baseline torque on hudds plus OFFSET_NM (harder braking) while ``pedal`` is pressed.

    Returns, for the offset steps: (applied brake torque, the driver's own brake torque computed
    here with the controller's numpy split, engine torque request applied, the driver's)."""
    params = PlantParams(driver_brake_authority=flag)
    spec = params.vehicle
    emap = load_engine_map()
    env = VecPlantEnv(1, "hudds", params, terminate_on_collision=False, autoreset=False)
    pol = BaselineController(spec=spec)
    pol.reset(1)
    obs, info = env.reset(seed=0)
    out = []
    for _ in range(steps):
        signals = env.signals()
        torque, gear = pol.act(obs, info["gear_mask"], signals)
        st = env.state[0]
        pressed = st[pedal] > 0.0
        if pressed:
            split = wheel_torque_to_actuators(
                torque, st["speed_mps"], st["gear"], signals.clutch_engaged, spec, emap
            )
            drv_brake = xbr_accel_to_brake_torque(
                split.xbr_accel_mps2, spec.mass_kg, spec.wheel_radius_m
            )[0]
            drv_engine = float(split.engine_torque_nm[0])
            torque = torque + OFFSET_NM
        obs, _r, _t, _tr, info = env.step((torque, gear))
        if pressed:
            st = env.state[0]
            out.append((st["brake_torque_nm"], drv_brake, st["engine_request_nm"], drv_engine))
    assert len(out) > 50, f"the drive pressed {pedal} on only {len(out)} steps"
    return np.array(out)


def test_driver_pedal_brakes_whatever_the_policy_asks():
    rows = _drive(True, "brake_pedal_pct")
    np.testing.assert_allclose(rows[:, 0], rows[:, 1], rtol=1e-9, atol=1e-6)
    assert np.all(rows[:, 2] <= rows[:, 3] + 1e-6)  # the engine may only give less
    free = _drive(False, "brake_pedal_pct")
    assert np.min(free[:, 0] - free[:, 1]) < -1000.0  # full authority brakes harder


def test_no_policy_brake_while_the_accelerator_is_pressed():
    rows = _drive(True, "accel_pedal_pct")
    assert np.all(rows[:, 0] == 0.0)
    free = _drive(False, "accel_pedal_pct")
    assert np.min(free[:, 0]) < -1000.0


def _baseline_state(flag: bool) -> np.ndarray:
    params = PlantParams(driver_brake_authority=flag)
    env = VecPlantEnv(1, "hudds", params, terminate_on_collision=False, autoreset=False)
    pol = BaselineController(spec=params.vehicle)
    pol.reset(1)
    obs, info = env.reset(seed=0)
    for _ in range(2000):
        obs, _r, _t, _tr, info = env.step(pol.act(obs, info["gear_mask"], env.signals()))
    return env.state[0].copy()


def test_the_baseline_is_unaffected():
    # the driver's torque is the baseline's: the rules change nothing for it, bit for bit
    assert _baseline_state(True).tobytes() == _baseline_state(False).tobytes()


def test_flooring_it_cannot_drive_into_a_stopping_lead_while_the_driver_brakes():
    from test_vec_env import HOLD, stop_cycle

    for flag, collides in ((True, False), (False, True)):
        env = VecPlantEnv(
            1,
            stop_cycle(),
            PlantParams(driver_brake_authority=flag),
            terminate_on_collision=False,
            autoreset=False,
        )
        env.reset(seed=0)
        for _ in range(600):
            *_, truncated, _info = env.step((np.array([40000.0]), HOLD))
            if truncated[0]:
                break
        assert (env.state["collisions"][0] > 0) == collides
