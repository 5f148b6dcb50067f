"""The human driver (IDM, eq. 9) and the lead vehicle that drives the cycle.

The driver follows a lead vehicle whose speed is the drive cycle, optionally scaled by a seeded
random factor that changes every 60 s (training traffic). The driver's output is a desired
acceleration A_des; the plant turns it into pedal positions (``controller.pedals``) and everyone
downstream — reward, baseline, controller — uses the value reconstructed from the pedals.

:func:`idm_accel` is elementwise and numba-compatible: the plant's kernel compiles this same
function. The lead vehicle's speed (cycle x scale) is evaluated in the kernel
(``plant_sim.dynamics.lead_speed``) from the knots made here.
"""

from __future__ import annotations

import math

import numpy as np

from plant_sim.params import DriverParams, LeadRandomization

#: The IDM's interaction term divides by the gap; below this the gap is treated as this value.
MIN_GAP_FOR_IDM_M = 0.01


def idm_accel(
    speed_mps,
    lead_speed_mps,
    gap_m,
    max_accel_mps2: float,
    comfortable_decel_mps2: float,
    accel_exponent: float,
    time_headway_s: float,
    min_gap_m: float,
    desired_speed_mps: float,
):
    """IDM desired acceleration (Treiber, Hennecke & Helbing 2000), eq. (9) of the paper::

        s* = s0 + max(0, V T + V dV / (2 sqrt(A_max b))),   dV = V - V_lead
        A_des = A_max [1 - (V / V_des)^delta - (s* / S_r)^2]

    The result is unbounded below (an emergency); the pedal mapping limits it to the brakes'
    full scale.
    """
    dv = speed_mps - lead_speed_mps
    interaction = speed_mps * time_headway_s + speed_mps * dv / (
        2.0 * math.sqrt(max_accel_mps2 * comfortable_decel_mps2)
    )
    s_star = min_gap_m + np.maximum(interaction, 0.0)
    gap = np.maximum(gap_m, MIN_GAP_FOR_IDM_M)
    ratio = np.maximum(speed_mps, 0.0) / desired_speed_mps
    if accel_exponent == 4.0:  # the paper's delta: two multiplications instead of pow()
        ratio2 = ratio * ratio
        free = ratio2 * ratio2
    else:
        free = ratio**accel_exponent
    closeness = s_star / gap
    return max_accel_mps2 * (1.0 - free - closeness * closeness)


def idm_accel_params(
    speed_mps: np.ndarray, lead_speed_mps: np.ndarray, gap_m: np.ndarray, driver: DriverParams
) -> np.ndarray:
    """:func:`idm_accel` with a :class:`DriverParams`."""
    return idm_accel(
        np.asarray(speed_mps, np.float64),
        np.asarray(lead_speed_mps, np.float64),
        np.asarray(gap_m, np.float64),
        driver.max_accel_mps2,
        driver.comfortable_decel_mps2,
        driver.accel_exponent,
        driver.time_headway_s,
        driver.min_gap_m,
        driver.desired_speed_mps,
    )


def make_lead_knots(
    rng: np.random.Generator | None,
    num_vehicles: int,
    duration_s: float,
    lead: LeadRandomization,
) -> np.ndarray:
    """``[N, K]`` knot scales covering ``duration_s``; all ones when ``rng`` is None."""
    count = math.ceil(duration_s / lead.interval_s) + 2
    if rng is None or lead.amplitude == 0.0:
        return np.ones((num_vehicles, count))
    return rng.uniform(1.0 - lead.amplitude, 1.0 + lead.amplitude, size=(num_vehicles, count))
