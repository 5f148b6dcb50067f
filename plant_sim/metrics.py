"""Per-run metrics: fuel economy, acceleration tracking, shifting, safety, engine operating points.

Units and conventions:

* fuel volume = fuel mass / ``controller.engine_map.DIESEL_DENSITY_KG_PER_L`` (0.836 kg/L,
  VECTO's reference diesel);
* MPG in miles per **US** gallon (3.785411784 L, 1 mile = 1609.344 m);
* L/100 km = litres / (distance / 100 km), so MPG x L/100km = 235.215;
* accel RMSE is over every control step of the run, between the driver's A_des at the start of
  the step and the acceleration achieved over it (the pairing of the reward's first term);
* shifts are accepted gear changes; shift overrides are infeasible requests the vehicle refused;
* collisions count the times the bumper-to-bumper gap reached 0.

Everything here is a pure function of the kernel's episode accumulators or of a recorded trace.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from controller.engine_map import DIESEL_DENSITY_KG_PER_L, EngineMap

LITRES_PER_US_GALLON = 3.785411784
METRES_PER_MILE = 1609.344
#: Keys of each cycle entry in ``evaluate``'s JSON; later issues rely on them.
JSON_KEYS = (
    "mpg",
    "fuel_kg",
    "l_per_100km",
    "accel_rmse",
    "shifts",
    "shift_overrides",
    "collisions",
    "min_gap_m",
    "distance_km",
    "duration_s",
)


def fuel_economy(
    fuel_kg: float, distance_m: float, density_kg_per_l: float = DIESEL_DENSITY_KG_PER_L
) -> tuple[float, float]:
    """(MPG US, L/100 km); MPG is inf without fuel, L/100 km is inf without distance."""
    litres = fuel_kg / density_kg_per_l
    mpg = (
        math.inf
        if litres <= 0
        else (distance_m / METRES_PER_MILE) / (litres / LITRES_PER_US_GALLON)
    )
    l_per_100km = math.inf if distance_m <= 0 else litres / (distance_m / 100_000.0)
    return mpg, l_per_100km


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one vehicle over one run."""

    mpg: float
    """Miles per US gallon."""
    fuel_kg: float
    """Fuel burnt."""
    l_per_100km: float
    """Litres per 100 km."""
    accel_rmse: float
    """RMS of A_des,t - A_e,t+1 (m/s²)."""
    shifts: int
    """Accepted gear changes."""
    shift_overrides: int
    """Shift requests the vehicle refused as infeasible."""
    collisions: int
    """Times the gap to the lead reached zero."""
    min_gap_m: float
    """Smallest bumper-to-bumper gap."""
    distance_km: float
    """Distance driven."""
    duration_s: float
    """Simulated time."""
    steps: int
    """Control steps."""

    def to_json_dict(self) -> dict[str, float | int | None]:
        """The ``evaluate`` JSON entry; non-finite numbers become null."""
        out: dict[str, float | int | None] = {}
        for key, value in asdict(self).items():
            if isinstance(value, float) and not math.isfinite(value):
                out[key] = None
            else:
                out[key] = value
        return out


def metrics_from_accumulators(
    fuel_g: float,
    distance_m: float,
    sq_accel_error: float,
    steps: int,
    shifts: int,
    overrides: int,
    collisions: int,
    min_gap_m: float,
    duration_s: float,
) -> RunMetrics:
    """Build :class:`RunMetrics` from the kernel's per-episode accumulators."""
    fuel_kg = fuel_g / 1000.0
    mpg, l100 = fuel_economy(fuel_kg, distance_m)
    rmse = math.sqrt(sq_accel_error / steps) if steps > 0 else math.nan
    return RunMetrics(
        mpg=mpg,
        fuel_kg=fuel_kg,
        l_per_100km=l100,
        accel_rmse=rmse,
        shifts=int(shifts),
        shift_overrides=int(overrides),
        collisions=int(collisions),
        min_gap_m=float(min_gap_m),
        distance_km=distance_m / 1000.0,
        duration_s=float(duration_s),
        steps=int(steps),
    )


def metrics_from_state(state_row: np.void) -> RunMetrics:
    """:class:`RunMetrics` of one row of :data:`plant_sim.dynamics.STATE_DTYPE`."""
    return metrics_from_accumulators(
        fuel_g=float(state_row["fuel_g"]),
        distance_m=float(state_row["position_m"]),
        sq_accel_error=float(state_row["sq_accel_error"]),
        steps=int(state_row["step"]),
        shifts=int(state_row["shifts"]),
        overrides=int(state_row["overrides"]),
        collisions=int(state_row["collisions"]),
        min_gap_m=float(state_row["min_gap_m"]),
        duration_s=float(state_row["time_s"]),
    )


def metrics_from_trace(
    trace: dict[str, np.ndarray],
    control_period_s: float,
    *,
    initial_gear: int = 1,
    initial_gap_m: float,
) -> RunMetrics:
    """Recompute :class:`RunMetrics` from a recorded per-step trace of one vehicle.

    ``trace`` arrays are indexed by step and hold the state *after* each step, except
    ``accel_des_prev_mps2``, the driver's demand *before* it. Used to cross-check the kernel's
    accumulators and to get metrics of a part of a run.
    """
    fuel_g = float(np.sum(trace["fuel_rate_gps"]) * control_period_s)
    err = trace["accel_des_prev_mps2"] - trace["accel_mps2"]
    gap = trace["gap_m"]
    touching = gap <= 0.0
    collisions = int(np.sum(touching & ~np.concatenate([[False], touching[:-1]])))
    sel = trace["selected_gear"]
    shifts = int(np.sum(sel[1:] != sel[:-1]) + (sel[0] != initial_gear))
    return metrics_from_accumulators(
        fuel_g=fuel_g,
        distance_m=float(trace["position_m"][-1]),
        sq_accel_error=float(np.sum(err * err)),
        steps=int(err.size),
        shifts=shifts,
        overrides=int(np.sum(trace["shift_overridden"])),
        collisions=collisions,
        min_gap_m=float(min(np.min(gap), initial_gap_m)),
        duration_s=float(err.size * control_period_s),
    )


def operating_points(
    engine_speed_rpm: np.ndarray,
    engine_torque_nm: np.ndarray,
    fuel_rate_gps: np.ndarray,
    engine_map: EngineMap,
) -> dict[str, float]:
    """Summary of where the engine ran (each sample one control period).

    Returns time-weighted mean speed and torque, the share of time at idle speed (within 1 rpm),
    under load (torque > 0) and on overrun (fuel cut-off), and the work-weighted BSFC.
    """
    n = np.asarray(engine_speed_rpm, np.float64)
    t = np.asarray(engine_torque_nm, np.float64)
    f = np.asarray(fuel_rate_gps, np.float64)
    power_kw = np.maximum(t, 0.0) * n / 60.0 * 2.0 * np.pi / 1000.0
    work_kwh = float(np.sum(power_kw)) / 3600.0
    fuel_under_load_g = float(np.sum(f[t > 0]))
    return {
        "mean_engine_speed_rpm": float(np.mean(n)),
        "mean_engine_torque_nm": float(np.mean(t)),
        "idle_share": float(np.mean(np.abs(n - engine_map.idle_speed_rpm) < 1.0)),
        "load_share": float(np.mean(t > 0.0)),
        "overrun_share": float(np.mean(f == 0.0)),
        "bsfc_g_per_kwh": fuel_under_load_g / work_kwh if work_kwh > 0 else math.nan,
    }


def speed_torque_histogram(
    engine_speed_rpm: np.ndarray,
    engine_torque_nm: np.ndarray,
    speed_edges_rpm: np.ndarray | None = None,
    torque_edges_nm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time share per (speed, torque) cell: (counts / total, speed edges, torque edges)."""
    se = np.arange(500.0, 2701.0, 100.0) if speed_edges_rpm is None else speed_edges_rpm
    te = np.arange(-200.0, 1301.0, 50.0) if torque_edges_nm is None else torque_edges_nm
    hist, _, _ = np.histogram2d(engine_speed_rpm, engine_torque_nm, bins=(se, te))
    total = max(float(hist.sum()), 1.0)
    return hist / total, se, te
