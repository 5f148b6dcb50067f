"""Gymnasium ``Env`` wrapper around the batched plant with one vehicle.

Spaces:

* observation: ``Box(4,)`` float32 = [V_e m/s, A_e m/s², A_des m/s², n_g] (see
  :data:`plant_sim.env.OBS_LOW` / ``OBS_HIGH``);
* action: ``Dict(wheel_torque=Box(1,) in [-1, 1], gear_cmd=Discrete(3, start=-1))``:
  ``wheel_torque`` is the wheel torque as a fraction of T_t,max (the vehicle's largest wheel
  torque, ``env.metadata["wheel_torque_scale_nm"]``, 54,742 N·m for the shipped truck), so
  the Box is symmetric and normalised as RL libraries expect; ``gear_cmd`` is -1 (down),
  0 (hold) or +1 (up) directly.

:class:`BoxActionTruckEnv` flattens the action to one ``Box(2,)`` in [-1, 1] (torque fraction,
gear as a continuous value: below -1/3 down, above +1/3 up) for learners that take only a Box
(Stable-Baselines3 SAC and PPO).

``info["gear_mask"]`` is the (down, hold, up) feasibility of the next action and
``info["action_mask"]`` the same as int8, for Gymnasium-style masking of the Discrete part.
The episode is truncated at the end of the cycle and terminated on a collision (see
:mod:`plant_sim.env`); after either, call ``reset`` (no autoreset inside a single ``Env``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from plant_sim.cycles import Cycle
from plant_sim.env import OBS_HIGH, OBS_LOW, ActionError, VecPlantEnv
from plant_sim.params import PlantParams
from plant_sim.reward import RewardConfig
from plant_sim.road import GradeProfile


class TruckEnv(gym.Env):
    """One truck following the lead on a drive cycle, as a Gymnasium environment."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    """Per instance also ``wheel_torque_scale_nm``: N·m per unit of the ``wheel_torque``
    action (T_t,max of the vehicle)."""

    def __init__(
        self,
        cycle: str | Cycle = "ftp_hudds",
        params: PlantParams | None = None,
        *,
        grade: GradeProfile | None = None,
        reward: RewardConfig | str | None = None,
        randomize_lead: bool = False,
        terminate_on_collision: bool = True,
    ) -> None:
        super().__init__()
        self._vec = VecPlantEnv(
            1,
            cycle,
            params,
            grade=grade,
            reward=reward,
            randomize_lead=randomize_lead,
            terminate_on_collision=terminate_on_collision,
            autoreset=False,
        )
        self.wheel_torque_scale_nm = float(self._vec.wheel_torque_max_nm)
        self.metadata = {**type(self).metadata, "wheel_torque_scale_nm": self.wheel_torque_scale_nm}
        self.observation_space = spaces.Box(
            low=OBS_LOW.astype(np.float32), high=OBS_HIGH.astype(np.float32), dtype=np.float32
        )
        self.action_space = spaces.Dict(
            {
                "wheel_torque": spaces.Box(low=-1.0, high=1.0, shape=(1,), dtype=np.float32),
                "gear_cmd": spaces.Discrete(3, start=-1),
            }
        )

    @property
    def vec_env(self) -> VecPlantEnv:
        """The underlying one-vehicle batched environment."""
        return self._vec

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        # Gymnasium semantics: a seeded reset re-creates the generator, an unseeded one goes on.
        if seed is not None:
            obs, info = self._vec.reset(seed=seed)
        else:
            obs, info = self._vec.reset(seed=int(self.np_random.integers(2**31)))
        return self._obs(obs), self._info(info)

    def step(self, action: dict[str, Any]) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """``action["wheel_torque"]`` in [-1, 1] (times ``wheel_torque_scale_nm``; values
        outside are passed on scaled, not clipped) and ``action["gear_cmd"]`` in {-1, 0, 1}."""
        try:
            fraction, gear_cmd = action["wheel_torque"], action["gear_cmd"]
        except (KeyError, TypeError):
            raise ActionError(
                f"TruckEnv action must be a dict with wheel_torque (in [-1, 1]) and gear_cmd, "
                f"got {action!r}"
            ) from None
        torque = np.asarray(fraction, dtype=np.float64).reshape(1) * self.wheel_torque_scale_nm
        gear = np.asarray(gear_cmd).reshape(1)
        obs, reward, terminated, truncated, info = self._vec.step((torque, gear))
        return (
            self._obs(obs),
            float(reward[0]),
            bool(terminated[0]),
            bool(truncated[0]),
            self._info(info),
        )

    @staticmethod
    def _obs(obs: np.ndarray) -> np.ndarray:
        return np.clip(obs[0], OBS_LOW, OBS_HIGH).astype(np.float32)

    @staticmethod
    def _info(info: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {
            "gear_mask": info["gear_mask"][0].copy(),
            "action_mask": info["gear_mask"][0].astype(np.int8),
        }
        if "reward_terms" in info:
            out["reward_terms"] = info["reward_terms"][0].copy()
            out["shift_overridden"] = bool(info["shift_overridden"][0])
        if "episode" in info:
            out["episode"] = {k: float(v[0]) for k, v in info["episode"].items()}
        return out


class BoxActionTruckEnv(gym.ActionWrapper):
    """:class:`TruckEnv` with one ``Box(2,)`` action in [-1, 1]: [torque fraction, gear].

    The gear value is read as -1 below -1/3, +1 above +1/3, else 0 (hold): equal thirds of
    the Box, so a uniform random action shifts down, holds and shifts up equally often.
    For learners that take a single Box (Stable-Baselines3 SAC, PPO with a Gaussian policy).
    """

    def __init__(self, env: TruckEnv) -> None:
        super().__init__(env)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(2,), dtype=np.float32)

    def action(self, action: np.ndarray) -> dict[str, Any]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ActionError(f"BoxActionTruckEnv action must have shape (2,), got {a.shape}")
        g = a[1]
        if not np.isfinite(g):
            raise ActionError(f"BoxActionTruckEnv gear value is not finite: {g!r}")
        gear = -1 if g < -1.0 / 3.0 else (1 if g > 1.0 / 3.0 else 0)
        return {"wheel_torque": a[:1], "gear_cmd": gear}
