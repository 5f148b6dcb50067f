"""Batched environment semantics: shapes, masks, termination vs truncation, autoreset, seeding."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from plant_sim.cycles import Cycle
from plant_sim.env import OBS_HIGH, OBS_LOW, ActionError, VecPlantEnv
from plant_sim.gym_env import BoxActionTruckEnv, TruckEnv
from plant_sim.params import PlantParams

HOLD = np.zeros(1, np.int64)
#: The policy's torque with full braking authority: with the supervisor's brake rules (the
#: default) the driver's pedal brakes and no policy can drive into the lead.
FULL_AUTHORITY = PlantParams(driver_brake_authority=False)


def short_cycle(duration_s: float = 3.0, speed: float = 2.0) -> Cycle:
    t = np.array([0.0, 1.0, duration_s])
    return Cycle(name="short", time_s=t, speed_mps=np.array([0.0, speed, 0.0]), source="test")


def stop_cycle() -> Cycle:
    t = np.array([0.0, 2.0, 12.0, 20.0, 60.0])
    v = np.array([0.0, 0.0, 10.0, 0.0, 0.0])
    return Cycle(name="stop", time_s=t, speed_mps=v, source="test")


def test_reset_and_step_shapes():
    env = VecPlantEnv(3, "hudds")
    obs, info = env.reset(seed=0)
    assert obs.shape == (3, 4) and obs.dtype == np.float64
    np.testing.assert_array_equal(obs, [[0, 0, 0, 1]] * 3)
    np.testing.assert_array_equal(info["gear_mask"], [[False, True, False]] * 3)
    obs, rew, term, trunc, info = env.step((np.full(3, 3000.0), np.zeros(3, np.int64)))
    assert rew.shape == term.shape == trunc.shape == (3,)
    assert info["gear_mask"].shape == (3, 3) and info["reward_terms"].shape == (3, 5)
    assert np.all(obs[:, 0] > 0) and np.all(np.isfinite(rew))
    assert env.metadata["autoreset_mode"] == "same-step"


def test_truncation_at_cycle_end_with_same_step_autoreset():
    env = VecPlantEnv(1, short_cycle())
    env.reset(seed=0)
    for k in range(30):
        obs, _r, term, trunc, info = env.step((np.array([2000.0]), HOLD))
        if k < 29:
            assert not trunc[0] and "final_obs" not in info
    assert trunc[0] and not term[0]
    assert info["_final_obs"][0] and info["_episode"][0]
    assert info["final_obs"][0, 0] > 0  # the finished episode's last speed
    np.testing.assert_array_equal(obs[0], [0, 0, 0, 1])  # the new episode's first obs
    assert info["episode"]["length"][0] == 30
    assert env.state["step"][0] == 0
    env.step((np.array([2000.0]), HOLD))  # and it goes on


def test_collision_terminates_and_only_that_row_is_reset():
    env = VecPlantEnv(2, stop_cycle(), FULL_AUTHORITY)
    env.reset(seed=0)
    torque = np.array([40000.0, 0.0])  # vehicle 0 floors it into the stopping lead
    for _ in range(600):
        _obs, _r, term, trunc, info = env.step((torque, np.zeros(2, np.int64)))
        if term.any():
            break
    assert term[0] and not trunc[0] and not term[1]
    assert info["episode"]["collisions"][0] == 1
    assert np.isnan(info["final_obs"][1]).all() and not info["_final_obs"][1]
    assert env.state["step"][0] == 0 and env.state["step"][1] > 0


def test_evaluation_mode_counts_collisions_and_drives_on():
    env = VecPlantEnv(
        1, stop_cycle(), FULL_AUTHORITY, terminate_on_collision=False, autoreset=False
    )
    env.reset(seed=0)
    for _ in range(600):
        _obs, _r, term, trunc, _info = env.step((np.array([40000.0]), HOLD))
        assert not term[0]
        if trunc[0]:
            break
    assert trunc[0] and env.state["collisions"][0] >= 1
    with pytest.raises(RuntimeError, match="autoreset is off"):
        env.step((np.array([0.0]), HOLD))


def test_infeasible_shift_is_overridden_and_flagged():
    env = VecPlantEnv(1, "hudds")
    env.reset(seed=0)
    _obs, _r, _t, _tr, info = env.step((np.array([0.0]), np.array([1])))
    assert info["shift_overridden"][0] and env.state["overrides"][0] == 1
    assert env.state["target_gear"][0] == 1


@pytest.mark.parametrize(
    ("action", "message"),
    [
        ((np.zeros(2), np.zeros(2)), r"wheel_torque_nm must have shape \(1,\)"),
        ((np.array([np.nan]), HOLD), "not finite for vehicles \\[0\\]"),
        ((np.zeros(1), np.array([2])), "gear_cmd must be -1, 0 or \\+1"),
        ((np.zeros(1), np.array([0.5])), "gear_cmd must be -1, 0 or \\+1"),
        ({"wheel_torque_nm": np.zeros(1)}, "missing 'gear_cmd'"),
        (np.zeros(1), "actions must be"),
    ],
)
def test_bad_actions_are_rejected(action, message):
    env = VecPlantEnv(1, "hudds")
    env.reset(seed=0)
    with pytest.raises(ActionError, match=message):
        env.step(action)


def test_dict_actions_and_step_before_reset():
    env = VecPlantEnv(1, "hudds")
    with pytest.raises(RuntimeError, match="reset"):
        env.step((np.zeros(1), HOLD))
    env.reset()
    env.step({"wheel_torque_nm": np.array([100.0]), "gear_cmd": np.array([0])})


def _lead_trace(env: VecPlantEnv, seed: int | None) -> np.ndarray:
    env.reset(seed=seed)
    out = []
    for _ in range(900):
        env.step((np.zeros(2), np.zeros(2, np.int64)))
        out.append(env.state["lead_speed_mps"].copy())
    return np.array(out)


def test_seeding_follows_gymnasium():
    a = _lead_trace(VecPlantEnv(2, "hudds", randomize_lead=True), seed=7)
    b = _lead_trace(VecPlantEnv(2, "hudds", randomize_lead=True), seed=7)
    c = _lead_trace(VecPlantEnv(2, "hudds", randomize_lead=True), seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(a[:, 0], a[:, 1])  # each vehicle gets its own traffic
    env = VecPlantEnv(2, "hudds", randomize_lead=True)
    first = _lead_trace(env, seed=7)
    second = _lead_trace(env, seed=None)  # unseeded reset continues the generator
    np.testing.assert_array_equal(first, a)
    assert not np.array_equal(first, second)


def test_parallel_kernel_is_bit_identical_to_the_serial_one():
    envs = [VecPlantEnv(64, "hudds", parallel=par, randomize_lead=True) for par in (False, True)]
    obs = [e.reset(seed=5)[0] for e in envs]
    rng = np.random.default_rng(0)
    for _ in range(300):
        action = (rng.uniform(-5000, 20000, 64), rng.integers(-1, 2, 64))
        outs = [e.step(action) for e in envs]
        np.testing.assert_array_equal(outs[0][0], outs[1][0])
        np.testing.assert_array_equal(outs[0][1], outs[1][1])
    np.testing.assert_array_equal(envs[0].state, envs[1].state)
    assert obs[0].shape == (64, 4)


def test_gymnasium_env_checker_passes_with_warnings_as_errors():
    # the torque action is normalised to [-1, 1]: the checker has nothing to advise
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(TruckEnv("artemis_urban", randomize_lead=True), skip_render_check=True)
        check_env(TruckEnv(short_cycle()), skip_render_check=True)
        # the wrapper: every check passes; only the checker's note that it is a wrapper
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        check_env(BoxActionTruckEnv(TruckEnv(short_cycle())), skip_render_check=True)


def test_gymnasium_torque_action_is_a_fraction_of_the_metadata_scale():
    env = TruckEnv(short_cycle())
    scale = env.metadata["wheel_torque_scale_nm"]
    assert scale == env.vec_env.wheel_torque_max_nm > 50_000
    box = env.action_space["wheel_torque"]
    assert box.low.tolist() == [-1.0] and box.high.tolist() == [1.0]
    # the same wheel torque in N·m through the batched env gives the same trajectory
    vec = VecPlantEnv(1, short_cycle(), autoreset=False)
    env.reset(seed=3)
    vec.reset(seed=3)
    for frac in (0.05, 0.02, -0.01, 0.0):
        obs, r, *_ = env.step({"wheel_torque": np.array([frac], np.float32), "gear_cmd": 0})
        vobs, vr, *_ = vec.step((np.array([np.float32(frac) * scale]), HOLD))
        np.testing.assert_allclose(obs, np.clip(vobs[0], OBS_LOW, OBS_HIGH), 1e-6)
        assert r == pytest.approx(float(vr[0]))
    with pytest.raises(ActionError, match="wheel_torque"):
        env.step({"wheel_torque_nm": np.array([2000.0]), "gear_cmd": 0})


def test_box_action_wrapper_maps_thirds_to_gear_commands():
    env = BoxActionTruckEnv(TruckEnv(short_cycle()))
    assert env.action([0.5, -0.9])["gear_cmd"] == -1
    assert env.action([0.5, 0.0])["gear_cmd"] == 0
    assert env.action([0.5, 0.34])["gear_cmd"] == 1
    np.testing.assert_array_equal(env.action([0.5, 0.0])["wheel_torque"], [0.5])
    with pytest.raises(ActionError, match="not finite"):
        env.action([0.5, float("nan")])
    with pytest.raises(ActionError, match="shape"):
        env.action([0.5])


def test_gymnasium_env_runs_an_episode_to_truncation():
    env = TruckEnv(short_cycle())
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert info["action_mask"].tolist() == [0, 1, 0]
    for _ in range(30):
        obs, r, term, trunc, info = env.step(
            {
                "wheel_torque": np.array([2000.0 / env.wheel_torque_scale_nm], np.float32),
                "gear_cmd": 0,
            }
        )
        assert env.observation_space.contains(obs) and isinstance(r, float)
    assert trunc and not term and info["episode"]["length"] == 30
