"""An off-the-shelf learner on the Gymnasium env: Stable-Baselines3 PPO on ``TruckEnv``.

Shows that the env works as RL libraries expect (normalised Box action via
``BoxActionTruckEnv``, ``check_env`` clean): SB3's own env checker passes, a few thousand PPO
steps run through whole episodes (truncation at the cycle's end, reset), and the trained policy
drives an episode. Needs the ``train`` extra (torch, stable-baselines3).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.env_checker import check_env as sb3_check_env  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402

from plant_sim.cycles import Cycle  # noqa: E402
from plant_sim.gym_env import BoxActionTruckEnv, TruckEnv  # noqa: E402


def _cycle() -> Cycle:
    """A 40 s launch-cruise-stop: 400 steps an episode, so a short run spans several."""
    t = np.array([0.0, 2.0, 15.0, 30.0, 40.0])
    v = np.array([0.0, 0.0, 8.0, 8.0, 0.0])
    return Cycle(name="launch_stop", time_s=t, speed_mps=v, source="test")


def test_sb3_env_checker_accepts_the_box_action_env():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version")
        sb3_check_env(BoxActionTruckEnv(TruckEnv(_cycle())), warn=True)


@pytest.mark.slow
def test_sb3_ppo_trains_a_few_thousand_steps_and_drives_an_episode():
    env = Monitor(BoxActionTruckEnv(TruckEnv(_cycle())))
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=512,
        batch_size=128,
        n_epochs=2,
        policy_kwargs={"net_arch": [32, 32]},
        seed=0,
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=2048)
    assert model.num_timesteps >= 2048
    returns = env.get_episode_rewards()
    lengths = env.get_episode_lengths()
    assert len(returns) >= 4 and set(lengths) == {400}  # whole episodes, truncated at the end
    assert np.all(np.isfinite(returns))

    obs, _ = env.reset(seed=5)
    done, steps = False, 0
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        assert env.action_space.contains(action.astype(np.float32))
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.isfinite(reward) and env.observation_space.contains(obs)
        done = terminated or truncated
        steps += 1
    assert steps == 400 and truncated and info["episode"]["l"] == 400
