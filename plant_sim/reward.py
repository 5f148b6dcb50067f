"""Reward of eq. (7), a pure function of the transition's measured quantities::

    r = - W_A  |A_des,t - A_e,t+1| / dA_max
        - W_Tt |T_t,t| / T_t,max
        - W_fr mdot_f,t+1 / mdot_f,max
        - W_g  |n_g,t+1 - n_g,t|
        - W_pr (P_r,max,t+1 - P_r,t+1) / P_r,max

Definitions used here (the paper leaves some open; the choices are documented in docs/plant.md):

* A_e,t+1 is the mean acceleration over the control period, (V_t+1 - V_t) / dt.
* T_t,t is the policy's requested wheel torque (clipped to the action bounds, +-T_t,max).
* mdot_f,t+1 is the mean fuel rate over the period.
* n_g is the *selected* gear (the target while a shift is in process), so the shift penalty
  lands on the step whose command started the shift.
* P_r,t+1 = (T_fl(w_e) - max(T_e, 0)) w_e: the power the engine could still add at its operating
  point (0 during a shift: the driveline is open). P_r,max,t+1 is the best full-load power at the
  current road speed over all gears inside the engine's speed band (the launch gear at idle
  below that). P_r,max (no index) is the engine's rated power, so the term lies in [0, 1].
* Normalisers: dA_max = A_max + b = 5 m/s² (IDM's acceleration range), T_t,max the full-load
  wheel torque in first gear, mdot_f,max the largest fuel rate on the full-load curve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

#: Paper weight sets [W_A, W_Tt, W_fr, W_g, W_pr].
WEIGHTS_A = (0.65, 0.095, 0.15, 0.1, 0.005)
WEIGHTS_B = (0.65, 0.055, 0.15, 0.14, 0.005)
WEIGHT_SETS = {"A": WEIGHTS_A, "B": WEIGHTS_B}


class RewardError(ValueError):
    """Invalid reward configuration."""


@dataclass(frozen=True)
class RewardConfig:
    """Weights and normalisers of eq. (7)."""

    weights: tuple[float, float, float, float, float] = WEIGHTS_A
    """[W_A, W_Tt, W_fr, W_g, W_pr]; the paper's set A by default."""
    accel_error_max_mps2: float = 5.0
    """dA_max: A_max + b of the IDM."""
    wheel_torque_max_nm: float | None = None
    """T_t,max; None = full-load wheel torque in first gear (set by the environment)."""
    fuel_rate_max_gps: float | None = None
    """mdot_f,max; None = the fuel map's maximum on the full-load curve."""
    power_reserve_max_w: float | None = None
    """P_r,max; None = the engine's peak full-load power."""

    def __post_init__(self) -> None:
        w = tuple(float(x) for x in self.weights)
        if len(w) != 5 or any(not np.isfinite(x) or x < 0 for x in w):
            raise RewardError(f"weights must be 5 non-negative numbers, got {self.weights!r}")
        object.__setattr__(self, "weights", w)
        if not self.accel_error_max_mps2 > 0:
            raise RewardError(f"accel_error_max_mps2 must be > 0, got {self.accel_error_max_mps2}")
        for name in ("wheel_torque_max_nm", "fuel_rate_max_gps", "power_reserve_max_w"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise RewardError(f"{name} must be > 0 or None, got {value!r}")

    @classmethod
    def named(cls, name: str) -> RewardConfig:
        """The paper's weight set ``A`` or ``B``."""
        try:
            return cls(weights=WEIGHT_SETS[name.upper()])
        except KeyError:
            raise RewardError(
                f"unknown weight set {name!r}; choose from {sorted(WEIGHT_SETS)}"
            ) from None


class RewardTerms(NamedTuple):
    """The five normalised (non-negative) components before weighting."""

    accel_error: np.ndarray
    torque: np.ndarray
    fuel: np.ndarray
    shift: np.ndarray
    power_reserve: np.ndarray


def reward_terms(
    accel_des_mps2,
    accel_next_mps2,
    wheel_torque_nm,
    fuel_rate_next_gps,
    gear,
    gear_next,
    power_reserve_max_next_w,
    power_reserve_next_w,
    accel_error_max_mps2: float,
    wheel_torque_max_nm: float,
    fuel_rate_max_gps: float,
    power_reserve_max_w: float,
):
    """Normalised components of eq. (7); elementwise and numba-compatible."""
    return (
        np.abs(accel_des_mps2 - accel_next_mps2) / accel_error_max_mps2,
        np.abs(wheel_torque_nm) / wheel_torque_max_nm,
        fuel_rate_next_gps / fuel_rate_max_gps,
        np.abs(gear_next - gear) * 1.0,
        np.maximum(power_reserve_max_next_w - power_reserve_next_w, 0.0) / power_reserve_max_w,
    )


def weighted_reward(terms, w_accel: float, w_torque: float, w_fuel: float, w_shift, w_reserve):
    """r = -sum(W_k term_k); elementwise and numba-compatible."""
    return -(
        w_accel * terms[0]
        + w_torque * terms[1]
        + w_fuel * terms[2]
        + w_shift * terms[3]
        + w_reserve * terms[4]
    )


def reward(
    accel_des_mps2: np.ndarray,
    accel_next_mps2: np.ndarray,
    wheel_torque_nm: np.ndarray,
    fuel_rate_next_gps: np.ndarray,
    gear: np.ndarray,
    gear_next: np.ndarray,
    power_reserve_max_next_w: np.ndarray,
    power_reserve_next_w: np.ndarray,
    *,
    weights: tuple[float, float, float, float, float],
    accel_error_max_mps2: float,
    wheel_torque_max_nm: float,
    fuel_rate_max_gps: float,
    power_reserve_max_w: float,
) -> tuple[np.ndarray, RewardTerms]:
    """Eq. (7) for a batch (numpy). Returns the reward and its normalised terms."""
    terms = RewardTerms(
        *reward_terms(
            np.asarray(accel_des_mps2, np.float64),
            np.asarray(accel_next_mps2, np.float64),
            np.asarray(wheel_torque_nm, np.float64),
            np.asarray(fuel_rate_next_gps, np.float64),
            np.asarray(gear, np.float64),
            np.asarray(gear_next, np.float64),
            np.asarray(power_reserve_max_next_w, np.float64),
            np.asarray(power_reserve_next_w, np.float64),
            accel_error_max_mps2,
            wheel_torque_max_nm,
            fuel_rate_max_gps,
            power_reserve_max_w,
        )
    )
    return weighted_reward(terms, *weights), terms
