"""Batched environment: N trucks, one ``step(actions)``, Gymnasium-vector semantics.

Action per vehicle: wheel torque T_t (N·m, clipped to +-T_t,max) and shift command u_g in
{-1, 0, +1}. Observation per vehicle: s = [V_e m/s, A_e m/s², A_des m/s², n_g] (float64;
n_g is the selected gear 1..10). The feasible-shift mask ``(down, hold, up)`` for the *next*
action is ``info["gear_mask"]``; infeasible requests are overridden by the vehicle and counted,
never penalised (``info["shift_overridden"]``).

Episode ends:

* ``truncated`` — the drive cycle is over (a time limit: the truck could drive on, so learners
  should bootstrap from the final observation);
* ``terminated`` — a collision with the lead vehicle (gap <= 0), a failure with no future;
  only when ``terminate_on_collision`` (the default for training; evaluation counts collisions
  and drives on).

Autoreset mode is **same-step** (``gymnasium.vector.AutoresetMode.SAME_STEP``): a vehicle whose
episode ended is reset inside the same ``step`` call, the returned observation is the first one
of its new episode, and the last observation of the finished episode is in
``info["final_obs"]`` (rows valid where ``info["_final_obs"]``). Its episode metrics are in
``info["episode"]`` (dict of arrays, valid where ``info["_episode"]``). Only finished rows are
reset (masked), with fresh lead-speed randomisation when enabled. With ``autoreset=False`` the
finished state is kept and ``step`` refuses to run until ``reset`` (evaluation reads the final
state this way).

``parallel=True`` spreads the vehicles over numba's thread pool (``NUMBA_NUM_THREADS``, default
all cores); results are identical to the single-threaded kernel. Worth it from a few hundred
vehicles on, and only when the learner is not using the same cores.

Seeding follows Gymnasium: ``reset(seed=s)`` creates the random generator, an unseeded reset
continues it. Only the lead-speed randomisation is random; the physics is deterministic.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from controller.engine_map import EngineMap
from controller.policy_api import VehicleSignals
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.driver import make_lead_knots
from plant_sim.dynamics import (
    CLUTCH_CLOSED,
    CLUTCH_OPEN,
    STATE_DTYPE,
    env_step_kernel,
    env_step_kernel_parallel,
    reset_kernel,
)
from plant_sim.metrics import RunMetrics, metrics_from_state
from plant_sim.model import PlantModel
from plant_sim.params import PlantParams
from plant_sim.reward import RewardConfig
from plant_sim.road import GradeProfile

AUTORESET_MODE = "same-step"
#: Observation bounds (generous physical limits; A_des is limited by the pedal mapping).
OBS_LOW = np.array([0.0, -50.0, -8.0, 1.0])
OBS_HIGH = np.array([60.0, 50.0, 2.0, 10.0])
EPISODE_KEYS = (
    "return",
    "length",
    "mpg",
    "fuel_kg",
    "accel_rmse",
    "shifts",
    "shift_overrides",
    "collisions",
    "min_gap_m",
    "distance_km",
)


def signals_from_state(state: np.ndarray) -> VehicleSignals:
    """The measured signals of :class:`VehicleSignals` from state rows (env and single vehicle)."""
    clutch = state["clutch_state"]
    return VehicleSignals(
        grade_rad=state["grade_rad"].copy(),
        engine_speed_rpm=state["engine_speed_rpm"].copy(),
        shift_in_process=clutch == CLUTCH_OPEN,
        clutch_engaged=clutch == CLUTCH_CLOSED,
    )


class ActionError(ValueError):
    """An action batch has the wrong shape or invalid values."""


def _resolve_reward(reward: RewardConfig | str | None) -> RewardConfig:
    if reward is None:
        return RewardConfig()
    if isinstance(reward, str):
        return RewardConfig.named(reward)
    return reward


class VecPlantEnv:
    """N vehicles on one cycle, stepped together by one compiled kernel."""

    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AUTORESET_MODE}

    def __init__(
        self,
        num_envs: int = 1,
        cycle: str | Cycle = "ftp_hudds",
        params: PlantParams | None = None,
        *,
        grade: GradeProfile | None = None,
        reward: RewardConfig | str | None = None,
        randomize_lead: bool = False,
        terminate_on_collision: bool = True,
        autoreset: bool = True,
        parallel: bool = False,
        seed: int | None = None,
        engine_map: EngineMap | None = None,
        gear_decision_steps: int = 1,
    ) -> None:
        if not (isinstance(num_envs, (int, np.integer)) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = int(num_envs)
        self.cycle = load_cycle(cycle) if isinstance(cycle, str) else cycle
        self.params = PlantParams() if params is None else params
        self.model = PlantModel.build(
            self.params,
            self.cycle,
            grade=grade,
            reward=_resolve_reward(reward),
            engine_map=engine_map,
            terminate_on_collision=terminate_on_collision,
            gear_decision_steps=gear_decision_steps,
        )
        self.gear_decision_steps = int(gear_decision_steps)
        self.randomize_lead = bool(randomize_lead)
        self.autoreset = bool(autoreset)
        self._kernel = env_step_kernel_parallel if parallel else env_step_kernel
        self.wheel_torque_max_nm = self.model.wheel_torque_max_nm
        n = self.num_envs
        self._state = np.zeros(n, dtype=STATE_DTYPE)
        self._knots = make_lead_knots(None, n, self.cycle.duration_s, self.params.lead)
        self._obs = np.zeros((n, 4))
        self._mask = np.zeros((n, 3), dtype=np.bool_)
        self._reward = np.zeros(n)
        self._terms = np.zeros((n, 5))
        self._terminated = np.zeros(n, dtype=np.bool_)
        self._truncated = np.zeros(n, dtype=np.bool_)
        self._return = np.zeros(n)
        self._rng = np.random.default_rng(seed)
        self._has_reset = False
        self._finished = np.zeros(n, dtype=np.bool_)

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every vehicle. Returns ``(obs [N, 4], info)`` with ``info["gear_mask"]``."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._reset_rows(np.arange(self.num_envs))
        self._has_reset = True
        self._finished[:] = False
        return self._obs.copy(), {"gear_mask": self._mask.copy()}

    def step(
        self, actions: tuple[np.ndarray, np.ndarray] | dict[str, np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply ``(wheel_torque_nm [N], gear_cmd [N])`` for one control period."""
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        if self._finished.any():
            raise RuntimeError(
                "an episode has ended and autoreset is off: call reset() before step()"
            )
        torque, gear = self._check_actions(actions)
        self._kernel(
            self._state,
            torque,
            gear,
            self.model.record,
            self.model.tables,
            self._knots,
            self._obs,
            self._mask,
            self._reward,
            self._terms,
            self._terminated,
            self._truncated,
        )
        self._return += self._reward
        info: dict[str, Any] = {
            "reward_terms": self._terms.copy(),
            "shift_overridden": self._state["shift_overridden"].astype(bool),
        }
        done = self._terminated | self._truncated
        if done.any():
            rows = np.flatnonzero(done)
            final_obs = np.full_like(self._obs, np.nan)
            final_obs[rows] = self._obs[rows]
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            info["episode"] = self._episode_info(rows)
            info["_episode"] = done.copy()
            if self.autoreset:
                self._reset_rows(rows)
            else:
                self._finished |= done
        info["gear_mask"] = self._mask.copy()
        return (
            self._obs.copy(),
            self._reward.copy(),
            self._terminated.copy(),
            self._truncated.copy(),
            info,
        )

    def signals(self) -> VehicleSignals:
        """Measured signals for rule-based policies (grade, engine speed, shift/clutch)."""
        return signals_from_state(self._state)

    @property
    def state(self) -> np.ndarray:
        """Read-only view of the per-vehicle state (:data:`plant_sim.dynamics.STATE_DTYPE`)."""
        view = self._state.view()
        view.flags.writeable = False
        return view

    @property
    def control_period_s(self) -> float:
        """Simulated time per step."""
        return self.params.control_period_s

    def run_metrics(self) -> list[RunMetrics]:
        """Metrics of the episodes in progress (one per vehicle)."""
        return [metrics_from_state(row) for row in self._state]

    # -------------------------------------------------------------- helpers
    def _reset_rows(self, rows: np.ndarray) -> None:
        if self.randomize_lead:
            self._knots[rows] = make_lead_knots(
                self._rng, rows.size, self.cycle.duration_s, self.params.lead
            )
        self._return[rows] = 0.0
        reset_kernel(
            self._state,
            rows.astype(np.int64),
            self.model.record,
            self.model.tables,
            self._knots,
            self._obs,
            self._mask,
        )

    def _episode_info(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        n = self.num_envs
        out = {key: np.full(n, np.nan) for key in EPISODE_KEYS}
        for i in rows:
            m = metrics_from_state(self._state[i])
            out["return"][i] = self._return[i]
            out["length"][i] = m.steps
            out["mpg"][i] = m.mpg
            out["fuel_kg"][i] = m.fuel_kg
            out["accel_rmse"][i] = m.accel_rmse
            out["shifts"][i] = m.shifts
            out["shift_overrides"][i] = m.shift_overrides
            out["collisions"][i] = m.collisions
            out["min_gap_m"][i] = m.min_gap_m
            out["distance_km"][i] = m.distance_km
        return out

    def _check_actions(self, actions) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(actions, dict):
            try:
                torque, gear = actions["wheel_torque_nm"], actions["gear_cmd"]
            except KeyError as exc:
                raise ActionError(
                    f"action dict needs wheel_torque_nm and gear_cmd, missing {exc}"
                ) from None
        else:
            try:
                torque, gear = actions
            except (TypeError, ValueError):
                raise ActionError(
                    "actions must be (wheel_torque_nm, gear_cmd) or a dict with those keys"
                ) from None
        n = self.num_envs
        torque = np.asarray(torque, dtype=np.float64).reshape(-1)
        if torque.shape != (n,):
            raise ActionError(f"wheel_torque_nm must have shape ({n},), got {torque.shape}")
        if not np.isfinite(torque).all():
            bad = np.flatnonzero(~np.isfinite(torque))
            raise ActionError(f"wheel_torque_nm is not finite for vehicles {bad.tolist()}")
        gear_arr = np.asarray(gear).reshape(-1)
        if gear_arr.shape != (n,):
            raise ActionError(f"gear_cmd must have shape ({n},), got {gear_arr.shape}")
        gear_i = gear_arr.astype(np.int64)
        if (gear_i != gear_arr).any() or (np.abs(gear_i) > 1).any():
            bad = np.flatnonzero((gear_i != gear_arr) | (np.abs(gear_i) > 1))
            raise ActionError(
                f"gear_cmd must be -1, 0 or +1; vehicles {bad.tolist()} got "
                f"{gear_arr[bad].tolist()}"
            )
        return torque, gear_i
