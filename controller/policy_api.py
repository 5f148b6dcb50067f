"""The one interface every powertrain policy implements: baseline, DP oracle, ONNX actor.

A policy sees what the paper's agent sees, the state s = [V_e, A_e, A_des, n_g] and the mask of
feasible shift commands, plus a few measured signals that rule-based controllers need and that
the vehicle broadcasts anyway (road grade, engine speed, shift in process, clutch state). A
learned actor ignores the signals; the paper's baseline uses them for road-load compensation and
for the effective mass. Evaluation (``ecoshift evaluate``), the batched environment and the
controller process all drive policies through this protocol, so a policy file plugs into any of
them.

Conventions (batch of N vehicles):

* ``obs``: float ``[N, 4]`` = speed m/s, acceleration m/s², desired acceleration m/s², gear 1..10
  (the *selected* gear, i.e. the target while a shift is in process).
* ``gear_mask``: bool ``[N, 3]`` = (down, hold, up) feasible; hold is always true.
* returns ``(wheel_torque_nm [N] float64, gear_cmd [N] int8 in {-1, 0, +1})``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

#: Column order of the observation.
OBS_SPEED, OBS_ACCEL, OBS_ACCEL_DES, OBS_GEAR = 0, 1, 2, 3
OBS_NAMES = ("speed_mps", "accel_mps2", "accel_des_mps2", "gear")


@dataclass(frozen=True, eq=False)
class VehicleSignals:
    """Measured signals beside the observation, arrays ``[N]``."""

    grade_rad: np.ndarray
    """Road grade at the vehicle (rad, uphill positive)."""
    engine_speed_rpm: np.ndarray
    """Engine speed (EEC1 SPN 190)."""
    shift_in_process: np.ndarray
    """ETC1 SPN 574: true while the gearbox is shifting (driveline open)."""
    clutch_engaged: np.ndarray
    """True when engine and wheels are rigidly coupled (no shift, no launch slip)."""

    @classmethod
    def flat_steady(cls, n: int) -> VehicleSignals:
        """Signals for ``n`` vehicles on a flat road, clutch closed, not shifting (tests)."""
        return cls(
            grade_rad=np.zeros(n),
            engine_speed_rpm=np.zeros(n),
            shift_in_process=np.zeros(n, dtype=bool),
            clutch_engaged=np.ones(n, dtype=bool),
        )


@runtime_checkable
class PowertrainPolicy(Protocol):
    """What ``evaluate`` and the controller loop call."""

    name: str
    """Short name for reports (``baseline``, ``dp``, a policy file name)."""

    def reset(self, num_vehicles: int) -> None:
        """Forget any internal state before a new episode for ``num_vehicles`` vehicles."""
        ...

    def act(
        self, obs: np.ndarray, gear_mask: np.ndarray, signals: VehicleSignals
    ) -> tuple[np.ndarray, np.ndarray]:
        """Wheel torque (N·m) and shift command for each vehicle."""
        ...
