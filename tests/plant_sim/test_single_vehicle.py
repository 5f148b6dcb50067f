"""Single-vehicle stepping (the CAN node's API) is the batched env's physics: same commands,
same trajectory. Plus the broadcast outputs and the "no command" fall-back to the baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.actuation import wheel_torque_to_actuators
from controller.baseline import BaselineController
from controller.engine_map import DIESEL_DENSITY_KG_PER_L, load_engine_map
from controller.pedals import PedalMap
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.env import VecPlantEnv
from plant_sim.params import PlantParams
from plant_sim.vehicle import (
    ActuatorCommand,
    CommandError,
    GearRequest,
    SingleVehiclePlant,
)

FIELDS = (
    "speed_mps",
    "position_m",
    "accel_mps2",
    "gear",
    "target_gear",
    "engine_speed_rpm",
    "engine_torque_nm",
    "brake_torque_nm",
    "fuel_g",
    "gap_m",
    "accel_des_mps2",
    "shifts",
    "overrides",
)


def _perturbed_actions(env_obs, mask, signals, rng, baseline):
    torque, gear = baseline.act(env_obs, mask, signals)
    torque = torque + rng.normal(0.0, 3000.0, torque.shape)
    flip = rng.random(torque.shape) < 0.05  # random (sometimes infeasible) shift requests
    gear = np.where(flip, rng.integers(-1, 2, torque.shape), gear).astype(np.int64)
    return torque, gear


def _command_for(plant: SingleVehiclePlant, torque: float, gear: int) -> ActuatorCommand:
    """What the controller process would send: the split at the state it observes."""
    st = plant.state
    _obs, _mask, signals = plant.observation()
    split = wheel_torque_to_actuators(
        np.array([torque]),
        st["speed_mps"],
        st["gear"],
        signals.clutch_engaged,
        plant.params.vehicle,
        plant.model.engine_map,
    )
    return ActuatorCommand(
        engine_torque_request_nm=float(split.engine_torque_nm[0]),
        brake_demand_mps2=float(split.xbr_accel_mps2[0]),
        gear_request=GearRequest(gear),
    )


def test_single_vehicle_stepping_equals_the_batched_env_with_n_1():
    rng = np.random.default_rng(3)
    baseline = BaselineController()
    # the raw split on both sides: the env's supervisor brake rules off (tested on their own)
    env = VecPlantEnv(
        1,
        "hudds",
        PlantParams(driver_brake_authority=False),
        terminate_on_collision=False,
        autoreset=False,
    )
    plant = SingleVehiclePlant("hudds")
    obs, info = env.reset(seed=0)
    plant.reset(seed=0)
    for _ in range(1500):
        torque, gear = _perturbed_actions(obs, info["gear_mask"], env.signals(), rng, baseline)
        cmd = _command_for(plant, float(torque[0]), int(gear[0]))
        obs, _r, _t, _tr, info = env.step((torque, gear))
        plant.step(cmd)
        for name in FIELDS:
            np.testing.assert_allclose(
                plant.state[name], env.state[name], rtol=1e-9, atol=1e-9, err_msg=name
            )
    assert env.state["shifts"][0] > 5 and env.state["overrides"][0] > 0


def test_batched_rows_equal_independent_single_vehicles():
    rng = np.random.default_rng(11)
    baseline = BaselineController()
    env = VecPlantEnv(
        3,
        "nycc",
        PlantParams(driver_brake_authority=False),
        terminate_on_collision=False,
        autoreset=False,
    )
    plants = [SingleVehiclePlant("nycc") for _ in range(3)]
    obs, info = env.reset(seed=0)
    for p in plants:
        p.reset(seed=0)
    for _ in range(700):
        torque, gear = _perturbed_actions(obs, info["gear_mask"], env.signals(), rng, baseline)
        cmds = [_command_for(p, float(torque[i]), int(gear[i])) for i, p in enumerate(plants)]
        obs, _r, _t, _tr, info = env.step((torque, gear))
        for p, c in zip(plants, cmds, strict=True):
            p.step(c)
    for i, p in enumerate(plants):
        for name in FIELDS:
            np.testing.assert_allclose(p.state[name][0], env.state[name][i], rtol=1e-9, atol=1e-9)
    assert len({float(env.state["position_m"][i]) for i in range(3)}) == 3  # really different


def test_no_commands_run_the_plants_own_baseline():
    city = load_cycle("nycc")
    keep = city.time_s <= 250.0
    city = Cycle("nycc250", city.time_s[keep], city.speed_mps[keep], "nycc, first 250 s")
    env = VecPlantEnv(1, city, terminate_on_collision=False, autoreset=False)
    baseline = BaselineController()
    plant = SingleVehiclePlant(city)
    obs, info = env.reset(seed=0)
    out = plant.reset(seed=0)
    while not out.done:
        torque, gear = baseline.act(obs, info["gear_mask"], env.signals())
        obs, _r, _t, _tr, info = env.step((torque, gear))
        out = plant.step(ActuatorCommand())
        assert not (out.torque_overridden or out.brake_overridden or out.gear_requested)
    for name in FIELDS:
        np.testing.assert_allclose(plant.state[name], env.state[name], rtol=1e-9, atol=1e-9)
    assert plant.metrics().collisions == 0 and plant.metrics().shifts > 10


def test_outputs_are_what_a_j1939_plant_broadcasts():
    plant = SingleVehiclePlant("hudds")
    emap = load_engine_map()
    pedals = PedalMap()
    out = plant.reset()
    assert out.current_gear == out.selected_gear == 1 and out.engine_speed_rpm == 600.0
    seen_shift = seen_brake = False
    while not out.done and out.time_s < 150:
        out = plant.step(ActuatorCommand())
        assert out.accel_des_mps2 == pytest.approx(
            float(pedals.to_accel(out.accelerator_pedal_pct, out.brake_pedal_pct))
        )
        assert out.accelerator_pedal_pct == 0.0 or out.brake_pedal_pct == 0.0
        assert out.brake_switch == (out.brake_pedal_pct > 0)
        assert out.fuel_rate_lph == pytest.approx(out.fuel_rate_gps * 3.6 / DIESEL_DENSITY_KG_PER_L)
        assert out.nominal_friction_torque_nm == pytest.approx(
            -float(emap.motoring_torque_nm(out.engine_speed_rpm))
        )
        assert out.output_shaft_speed_rpm == pytest.approx(
            out.wheel_speed_mps / 0.498 * 4.33 * 60 / (2 * math.pi)
        )
        demand = plant.driver_demand
        assert out.drivers_demand_engine_torque_nm == demand.engine_torque_nm
        if out.shift_in_process:
            seen_shift = True
            assert math.isnan(out.actual_gear_ratio) and not out.driveline_engaged
            assert abs(out.selected_gear - out.current_gear) == 1
        else:
            assert (
                out.actual_gear_ratio
                == plant.params.vehicle.drivetrain.gear_ratios[out.current_gear - 1]
            )
        if out.brake_torque_nm < 0:
            seen_brake = True
        assert 0.0 <= out.clutch_slip_pct <= 100.0
    assert seen_shift and seen_brake


def test_overrides_are_applied_and_reported():
    plant = SingleVehiclePlant("hudds")
    plant.reset()
    for _ in range(250):  # 25 s on the baseline: moving
        out = plant.step(ActuatorCommand())
    out = plant.step(ActuatorCommand(engine_torque_request_nm=123.0))
    assert out.torque_overridden and out.engine_torque_request_nm == 123.0
    out = plant.step(ActuatorCommand(brake_demand_mps2=-1.0))
    assert out.brake_overridden
    assert out.brake_torque_nm == pytest.approx(-1.0 * 0.498 * 9070.0)
    out = plant.step(ActuatorCommand(gear_request=GearRequest.DOWN))
    assert out.gear_requested
    assert out.shift_in_process or out.shift_overridden


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"engine_torque_request_nm": float("nan")}, "engine_torque_request_nm"),
        ({"brake_demand_mps2": "x"}, "brake_demand_mps2"),
        ({"gear_request": 5}, "gear_request"),
    ],
)
def test_bad_commands_are_rejected(kwargs, message):
    with pytest.raises(CommandError, match=message):
        ActuatorCommand(**kwargs)


def test_step_needs_reset_and_a_command():
    plant = SingleVehiclePlant("hudds")
    with pytest.raises(RuntimeError, match="reset"):
        plant.step(ActuatorCommand())
    plant.reset()
    with pytest.raises(CommandError, match="ActuatorCommand"):
        plant.step({"engine": 1})
