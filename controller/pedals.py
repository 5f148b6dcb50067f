"""Driver's desired acceleration A_des <-> accelerator and brake pedal positions.

On a truck the driver's wish reaches the ECU as pedal positions: EEC2 SPN 91 (accelerator pedal
position 1) and EBC1 SPN 521 (brake pedal position), both 0.4 %/bit from 0 to 100 %. The plant's
driver model produces A_des (m/s²), "presses" the pedals with this mapping, and the controller
reconstructs A_des from the two frames with the inverse. The plant itself only ever uses the
reconstructed value, so the in-process environment and the CAN path see exactly the same A_des.

The mapping is a documented convention, not a real pedal map (which would be a torque request
depending on engine speed):

* ``A_des >= 0``: accelerator = 100 % x A_des / accel_full_scale (2 m/s², IDM's A_max), brake 0;
* ``A_des <  0``: brake = 100 % x (-A_des) / brake_full_scale (8 m/s²), accelerator 0;
* both pedals are rounded to the nearest 0.4 % step, and clipped to 0..100 %.

So A_des is resolved to 0.008 m/s² when accelerating and 0.032 m/s² when braking, and limited to
[-8, 2] m/s². The inverse is exact on quantised pedals: ``pedals -> A_des -> pedals`` returns the
same pedal values, and ``A_des -> pedals -> A_des`` moves A_des by at most half a step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.floats import np_maximum, np_minimum

#: J1939 resolution of SPN 91 and SPN 521 (%/bit).
PEDAL_RESOLUTION_PCT = 0.4


class PedalMapError(ValueError):
    """A pedal mapping parameter is invalid."""


@dataclass(frozen=True)
class PedalMap:
    """Full-scale accelerations of the two virtual pedals."""

    accel_full_scale_mps2: float = 2.0
    """A_des at 100 % accelerator (the IDM's A_max, paper Table 1)."""
    brake_full_scale_mps2: float = 8.0
    """-A_des at 100 % brake pedal: the service brakes' full-scale deceleration."""
    resolution_pct: float = PEDAL_RESOLUTION_PCT
    """Pedal quantisation step (0.4 %/bit in J1939)."""

    def __post_init__(self) -> None:
        for name in ("accel_full_scale_mps2", "brake_full_scale_mps2", "resolution_pct"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise PedalMapError(f"{name} must be a positive finite number, got {value!r}")
        if self.resolution_pct > 100.0:
            raise PedalMapError(f"resolution_pct must be <= 100, got {self.resolution_pct!r}")

    def to_pedals(self, accel_des_mps2: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(accelerator %, brake %) for A_des, quantised."""
        return accel_to_pedals(
            np.asarray(accel_des_mps2, dtype=np.float64),
            self.accel_full_scale_mps2,
            self.brake_full_scale_mps2,
            self.resolution_pct,
        )

    def to_accel(
        self, accelerator_pct: np.ndarray | float, brake_pct: np.ndarray | float
    ) -> np.ndarray:
        """A_des reconstructed from the pedal positions (the controller's side)."""
        return pedals_to_accel(
            np.asarray(accelerator_pct, dtype=np.float64),
            np.asarray(brake_pct, dtype=np.float64),
            self.accel_full_scale_mps2,
            self.brake_full_scale_mps2,
        )

    def quantize(self, accel_des_mps2: np.ndarray | float) -> np.ndarray:
        """A_des as the controller will see it: through the pedals and back."""
        acc, brk = self.to_pedals(accel_des_mps2)
        return self.to_accel(acc, brk)


def quantize_pct(pct, resolution_pct: float):
    """Round a percentage to the nearest pedal step and clip it to 0..100 %."""
    steps = np.floor(np.minimum(np.maximum(pct, 0.0), 100.0) / resolution_pct + 0.5)
    return np.minimum(steps * resolution_pct, 100.0)


def accel_to_pedals(
    accel_des_mps2,
    accel_full_scale_mps2: float,
    brake_full_scale_mps2: float,
    resolution_pct: float,
):
    """(accelerator %, brake %) for A_des; elementwise, numba-compatible (self-contained, as the
    plant's kernel compiles it: it repeats :func:`quantize_pct` inline)."""
    accel_pct = np.minimum(100.0 * np.maximum(accel_des_mps2, 0.0) / accel_full_scale_mps2, 100.0)
    brake_pct = np.minimum(100.0 * np.maximum(-accel_des_mps2, 0.0) / brake_full_scale_mps2, 100.0)
    accelerator = np.minimum(np.floor(accel_pct / resolution_pct + 0.5) * resolution_pct, 100.0)
    brake = np.minimum(np.floor(brake_pct / resolution_pct + 0.5) * resolution_pct, 100.0)
    return accelerator, brake


def pedals_to_accel(
    accelerator_pct, brake_pct, accel_full_scale_mps2: float, brake_full_scale_mps2: float
):
    """A_des from pedal positions; elementwise, numba-compatible.

    If both pedals are pressed (never produced by the mapping, but possible on a real bus),
    braking wins: the accelerator is ignored while the brake pedal is above 0 %.
    """
    braking = brake_pct > 0.0
    accel = np.minimum(np.maximum(accelerator_pct, 0.0), 100.0) / 100.0 * accel_full_scale_mps2
    decel = np.minimum(np.maximum(brake_pct, 0.0), 100.0) / 100.0 * brake_full_scale_mps2
    return accel * np.logical_not(braking) - decel


def pedals_to_accel_one(
    accelerator_pct: float,
    brake_pct: float,
    accel_full_scale_mps2: float,
    brake_full_scale_mps2: float,
) -> float:
    """:func:`pedals_to_accel` for one vehicle in plain floats (the controller's hot path).

    The same operations in the same order with numpy's max/min semantics
    (:mod:`controller.floats`), so the result is bit-identical; a numpy ufunc on a scalar costs
    about a microsecond, this whole function less than one.
    """
    accel = np_minimum(np_maximum(accelerator_pct, 0.0), 100.0) / 100.0 * accel_full_scale_mps2
    decel = np_minimum(np_maximum(brake_pct, 0.0), 100.0) / 100.0 * brake_full_scale_mps2
    return accel * (0.0 if brake_pct > 0.0 else 1.0) - decel
