"""Where a drive's fuel goes, and the most any powertrain policy could save with the same motion.

A policy in this product changes only *how* the wheel torque is made (engine operating point:
gear, and how the torque is spread in time); the driver (IDM following the lead) decides where
the truck goes. :func:`fuel_budget` splits a recorded run (``plant_sim.rollout`` trace) into

* standstill fuel (engine idling with the truck stopped: no policy action changes it),
* fuel burnt under load (engine torque > 0, moving), with the positive engine work delivered,
* fuel burnt at or below zero torque while moving (idling through a shift or a launch),
* the service-brake energy at the wheels (work the engine did that the brakes turned into heat),

and :func:`same_motion_ceiling` bounds the MPG of *any* policy that delivers the same positive
engine work: every kWh at the map's best BSFC, the standstill fuel kept, nothing else burnt.
Beating that bound needs less engine work, i.e. a different motion (less braking), which the
acceleration-tracking requirement and the closed driver loop constrain. ``bench/fuel_ceiling.py``
prints the figures and probes torque shaping.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from controller.engine_map import EngineMap

#: Below this speed the truck counts as stopped for the budget.
STOPPED_SPEED_MPS = 0.1


@dataclass(frozen=True)
class FuelBudget:
    """Fuel of one run split by what the engine was doing (g, kWh)."""

    total_fuel_g: float
    standstill_fuel_g: float
    """Truck stopped (speed < 0.1 m/s): idle fuel."""
    load_fuel_g: float
    """Moving with engine torque > 0."""
    other_moving_fuel_g: float
    """Moving with engine torque <= 0 and still fuelled (idle through shifts and launches)."""
    positive_work_kwh: float
    """Engine work where its torque is > 0 (moving or not)."""
    load_bsfc_g_per_kwh: float
    """Fuel under load / positive work."""
    brake_energy_kwh: float
    """Service-brake energy at the wheels."""

    def to_json(self) -> dict[str, float]:
        """The budget as a plain dict."""
        return asdict(self)


def fuel_budget(trace: dict[str, np.ndarray], period_s: float, wheel_radius_m: float) -> FuelBudget:
    """Split a run's fuel (a ``plant_sim.rollout.run_policy`` trace, one row per period)."""
    f = np.asarray(trace["fuel_rate_gps"], np.float64) * period_s
    n = np.asarray(trace["engine_speed_rpm"], np.float64)
    t = np.asarray(trace["engine_torque_nm"], np.float64)
    v = np.asarray(trace["speed_mps"], np.float64)
    brake = np.asarray(trace["brake_torque_nm"], np.float64)
    stopped = v < STOPPED_SPEED_MPS
    loaded = t > 0.0
    power_w = np.where(loaded, t * n * 2.0 * math.pi / 60.0, 0.0)
    work_kwh = float(power_w.sum() * period_s / 3.6e6)
    load_fuel = float(f[loaded & ~stopped].sum())
    return FuelBudget(
        total_fuel_g=float(f.sum()),
        standstill_fuel_g=float(f[stopped].sum()),
        load_fuel_g=load_fuel,
        other_moving_fuel_g=float(f[~loaded & ~stopped].sum()),
        positive_work_kwh=work_kwh,
        load_bsfc_g_per_kwh=float(f[loaded].sum() / work_kwh) if work_kwh > 0 else math.nan,
        brake_energy_kwh=float((np.abs(brake) / wheel_radius_m * v).sum() * period_s / 3.6e6),
    )


def best_bsfc(engine_map: EngineMap, speed_step_rpm: float = 5.0, torque_step_nm: float = 5.0):
    """(g/kWh, rpm, N·m) of the map's most efficient point at or below the full-load curve."""
    speeds = np.arange(engine_map.idle_speed_rpm, engine_map.max_curve_speed_rpm, speed_step_rpm)
    best = (math.inf, math.nan, math.nan)
    for s in speeds:
        full = float(engine_map.full_load_torque_nm(s))
        torques = np.arange(torque_step_nm, full + 1e-9, torque_step_nm)
        if torques.size == 0:
            continue
        b = engine_map.bsfc_g_per_kwh(np.full_like(torques, s), torques)
        k = int(np.nanargmin(b))
        if b[k] < best[0]:
            best = (float(b[k]), float(s), float(torques[k]))
    return best


def same_motion_ceiling(budget: FuelBudget, bsfc_min_g_per_kwh: float) -> float:
    """Lowest fuel (g) for the same positive engine work: all of it at the best BSFC, plus the
    standstill idle fuel, nothing burnt elsewhere. The MPG ceiling is distance / this."""
    return budget.positive_work_kwh * bsfc_min_g_per_kwh + budget.standstill_fuel_g


@dataclass(frozen=True)
class SameMotionCeiling:
    """The MPG ceiling of a cycle for the baseline's motion (see :func:`same_motion_ceiling`)."""

    baseline_mpg: float
    mpg: float
    """Distance / (positive engine work x best BSFC + standstill idle fuel)."""
    gain_pct: float
    """The ceiling over the baseline, in %."""
    fuel_g: float
    best_bsfc_g_per_kwh: float
    budget: FuelBudget

    def to_json(self) -> dict:
        """Plain dict (the budget nested)."""
        out = asdict(self)
        out["budget"] = self.budget.to_json()
        return out


def same_motion_ceiling_of_run(
    trace: dict[str, np.ndarray],
    baseline_mpg: float,
    period_s: float,
    wheel_radius_m: float,
    engine_map: EngineMap,
    bsfc_min_g_per_kwh: float | None = None,
) -> SameMotionCeiling:
    """The same-motion ceiling of a baseline run (its trace and MPG), as an MPG.

    The distance is the run's, so the ceiling MPG is the baseline's times its fuel over the
    ceiling fuel. ``bsfc_min_g_per_kwh`` (from :func:`best_bsfc`) saves the map search when
    several cycles share a map."""
    budget = fuel_budget(trace, period_s, wheel_radius_m)
    if bsfc_min_g_per_kwh is None:
        bsfc_min_g_per_kwh = best_bsfc(engine_map)[0]
    fuel = same_motion_ceiling(budget, bsfc_min_g_per_kwh)
    ratio = budget.total_fuel_g / fuel if fuel > 0 else math.nan
    return SameMotionCeiling(
        baseline_mpg=float(baseline_mpg),
        mpg=float(baseline_mpg * ratio),
        gain_pct=float(100.0 * (ratio - 1.0)),
        fuel_g=float(fuel),
        best_bsfc_g_per_kwh=float(bsfc_min_g_per_kwh),
        budget=budget,
    )


def headroom_share_pct(mpg: float, baseline_mpg: float, ceiling_mpg: float) -> float:
    """Share of the baseline→ceiling headroom a controller captured, in %:
    100 (MPG − MPG_base) / (MPG_ceiling − MPG_base). NaN when there is no headroom; above 100
    means the motion changed (less engine work than the baseline's), below 0 a loss."""
    room = ceiling_mpg - baseline_mpg
    if not (math.isfinite(room) and room > 0 and math.isfinite(mpg)):
        return math.nan
    return 100.0 * (mpg - baseline_mpg) / room
