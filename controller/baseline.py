"""The paper's baseline powertrain controller, as pure batched functions.

"The baseline torque control consists of directly converting the driver's desired acceleration
to a traction torque for the powertrain model. The baseline shifting strategy implements a fuel
optimal strategy where u_g is chosen by minimizing a cost function J_k = mdot_f,k + q_c u_g,k.
This optimization is subject to the same operating constraints imposed by the vehicle system on
the RL controller. At each simulation step, the feasible gears are considered and evaluated with
the cost function." (Kerbel et al., section IV.)

Torque (``baseline_wheel_torque_nm``) — inverse dynamics of eq. (8) with the vehicle's nominal
parameters, i.e. A_des plus road-load compensation::

    T_t = r_w * (M_eff(n_g, clutch) A_des + m g C_r cos(psi) + rho C_d A_f V^2 / 2 + m g sin(psi))

Rolling resistance is only compensated while moving or when asked to move (it is static friction
at rest: a stopped truck with A_des <= 0 gets no drive torque, only brakes).

Shifting (``baseline_gear_command``) — every control step, for each feasible command
u in {-1, 0, +1} (the vehicle's own mask), the fuel rate the engine would burn in gear n_g + u to
deliver the same A_des at the current speed is looked up in the fuel map, and

    J(u) = mdot_f(n_g + u) + q_c * |u|      (``shift_cost_mode = "absolute"``, the default)
    J(u) = mdot_f(n_g + u) + q_c * u        (``shift_cost_mode = "signed"``, the paper's print)

is minimised (ties go to hold). A gear that cannot deliver the torque (the demand exceeds the
full-load curve there) is penalised by ``undeliverable_penalty_gps`` plus its shortfall, so a gear
that can deliver always wins and, if none can, the one closest to the demand is chosen.

The paper prints the cost as ``+ q_c u_g`` with u_g in {-1, 0, +1}. Taken literally that term
*rewards* every downshift by q_c (a bias towards the lower gear rather than a shift cost); with
this plant's 0.5 s torque interruption it makes the baseline downshift through the box on every
deceleration (fuel is zero in all gears on overrun) and shift about 600 times on ``ftp_hudds``.
The default reads it as a shift penalty, ``q_c |u_g|``, which gives 445 shifts on ``ftp_hudds``
against the paper's 466; the literal form stays available as ``shift_cost_mode="signed"``.
``q_c`` defaults to 0.08 g/s (about half the idle fuel rate). docs/plant.md has the numbers.

Everything here is numpy only and knows only what an ECU knows: the nominal vehicle spec, the
fuel map, and the measured signals of :class:`controller.policy_api.VehicleSignals`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.actuation import engine_to_wheel_torque, split_wheel_torque
from controller.drivetrain import kinematic_engine_speed_rpm
from controller.engine_map import EngineMap, load_engine_map
from controller.policy_api import OBS_ACCEL_DES, OBS_GEAR, OBS_SPEED, VehicleSignals
from controller.vehicle_spec import VehicleSpec

#: Below this speed a truck counts as standing still for rolling-resistance compensation.
STANDSTILL_SPEED_MPS = 0.05

SHIFT_COST_MODES = ("signed", "absolute")


class BaselineConfigError(ValueError):
    """A baseline parameter is invalid."""


@dataclass(frozen=True)
class BaselineConfig:
    """Tuning of the baseline's shift cost."""

    shift_cost_gps: float = 0.08
    """q_c in J = mdot_f + q_c u_g (g/s per gear step)."""
    shift_cost_mode: str = "absolute"
    """``absolute`` (+ q_c |u_g|, a shift penalty) or ``signed`` (+ q_c u_g, as printed)."""
    undeliverable_penalty_gps: float = 1000.0
    """Added to J for a gear whose full-load torque cannot deliver the demand."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.shift_cost_gps) and self.shift_cost_gps >= 0):
            raise BaselineConfigError(f"shift_cost_gps must be >= 0, got {self.shift_cost_gps!r}")
        if self.shift_cost_mode not in SHIFT_COST_MODES:
            raise BaselineConfigError(
                f"shift_cost_mode must be one of {SHIFT_COST_MODES}, got {self.shift_cost_mode!r}"
            )
        if not (self.undeliverable_penalty_gps > 0):
            raise BaselineConfigError(
                f"undeliverable_penalty_gps must be > 0, got {self.undeliverable_penalty_gps!r}"
            )


def baseline_wheel_torque_nm(
    accel_des_mps2: np.ndarray,
    speed_mps: np.ndarray,
    gear: np.ndarray,
    clutch_engaged: np.ndarray,
    grade_rad: np.ndarray,
    spec: VehicleSpec,
) -> np.ndarray:
    """Direct conversion of A_des into wheel torque (see the module docstring)."""
    a = np.asarray(accel_des_mps2, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    force = spec.road_load_force_n(v, grade_rad, rolling_resistance_acts(v, a))
    return inverse_dynamics_wheel_torque_nm(
        a, spec.effective_mass_kg(gear, clutch_engaged), force, spec.wheel_radius_m
    )


def rolling_resistance_acts(speed_mps, accel_mps2):
    """1.0 where rolling resistance acts (moving, or asked to move), else 0.0: it is static
    friction at rest. Elementwise and numba-compatible (the plant's kernel compiles it)."""
    return 1.0 * ((speed_mps > STANDSTILL_SPEED_MPS) | (accel_mps2 > 0.0))


def inverse_dynamics_wheel_torque_nm(accel_mps2, effective_mass_kg, road_load_n, wheel_radius_m):
    """Wheel torque that gives ``accel_mps2`` against ``road_load_n`` (eq. 8 solved for T_t).
    Elementwise and numba-compatible: the plant's kernel compiles it for the driver's demand."""
    return wheel_radius_m * (effective_mass_kg * accel_mps2 + road_load_n)


@dataclass(frozen=True, eq=False)
class GearOption:
    """What the engine would do in candidate gears (arrays ``[N, K]``)."""

    engine_speed_rpm: np.ndarray
    """Engine speed (idle while the clutch would slip)."""
    engine_torque_nm: np.ndarray
    """Requested engine torque to deliver the demand."""
    fuel_rate_gps: np.ndarray
    """Fuel rate at the (full-load-limited) operating point."""
    shortfall_wheel_torque_nm: np.ndarray
    """Wheel torque the engine cannot deliver in that gear (>= 0)."""
    overspeed: np.ndarray
    """True where the engine would exceed its governed maximum speed."""


def evaluate_gears(
    speed_mps: np.ndarray,
    accel_des_mps2: np.ndarray,
    grade_rad: np.ndarray,
    gears: np.ndarray,
    spec: VehicleSpec,
    engine_map: EngineMap,
) -> GearOption:
    """Fuel and deliverability of the A_des demand in each candidate gear.

    ``speed_mps``, ``accel_des_mps2`` and ``grade_rad`` are ``[N]``; ``gears`` is ``[N, K]``
    (1-based, already clipped into range). Used by the baseline (K = 3) and by the DP oracle
    (K = all gears).
    """
    dt = spec.drivetrain
    v = np.asarray(speed_mps, dtype=np.float64)[:, None]
    a = np.asarray(accel_des_mps2, dtype=np.float64)[:, None]
    psi = np.asarray(grade_rad, dtype=np.float64)[:, None]
    ratio = dt.total_ratio(gears)
    n_kin = kinematic_engine_speed_rpm(v, ratio, dt.wheel_radius_m)
    engaged = n_kin >= dt.idle_speed_rpm
    n = np.maximum(n_kin, dt.idle_speed_rpm)
    wheel = baseline_wheel_torque_nm(
        np.broadcast_to(a, ratio.shape),
        np.broadcast_to(v, ratio.shape),
        gears,
        engaged,
        np.broadcast_to(psi, ratio.shape),
        spec,
    )
    engine, _brake = split_wheel_torque(
        wheel, ratio, engine_map.motoring_torque_nm(n), dt.driveline_efficiency, engaged
    )
    full_load = engine_map.full_load_torque_nm(n)
    applied = np.minimum(engine, full_load)
    shortfall = np.maximum(
        wheel - engine_to_wheel_torque(applied, ratio, dt.driveline_efficiency), 0.0
    )
    return GearOption(
        engine_speed_rpm=n,
        engine_torque_nm=engine,
        fuel_rate_gps=engine_map.fuel_rate_gps(n, applied),
        shortfall_wheel_torque_nm=np.where(engine > full_load, shortfall, 0.0),
        overspeed=n_kin > dt.max_speed_rpm,
    )


def baseline_gear_command(
    speed_mps: np.ndarray,
    accel_des_mps2: np.ndarray,
    grade_rad: np.ndarray,
    gear: np.ndarray,
    gear_mask: np.ndarray,
    spec: VehicleSpec,
    engine_map: EngineMap,
    config: BaselineConfig,
    shift_cost_gps: np.ndarray | None = None,
) -> np.ndarray:
    """Fuel-optimal shift command ``[N]`` int8 in {-1, 0, +1} (see the module docstring).

    ``shift_cost_gps`` (``[N]``, optional) overrides ``config.shift_cost_gps`` per truck, so a
    sweep of q_c drives all its trucks in one batch (``plant_sim.baseline_sweep``)."""
    g = np.asarray(gear, dtype=np.int64)
    commands = np.array([0, -1, 1], dtype=np.int64)  # hold first: argmin ties go to hold
    candidates = np.clip(g[:, None] + commands[None, :], 1, spec.drivetrain.num_gears)
    option = evaluate_gears(speed_mps, accel_des_mps2, grade_rad, candidates, spec, engine_map)
    q_c = config.shift_cost_gps if shift_cost_gps is None else shift_cost_gps
    q_c = np.asarray(q_c, dtype=np.float64).reshape(-1, 1)  # [1, 1] or [N, 1]
    if config.shift_cost_mode == "signed":
        shift_cost = q_c * commands[None, :]
    else:
        shift_cost = q_c * np.abs(commands)[None, :]
    short = option.shortfall_wheel_torque_nm
    cost = (
        option.fuel_rate_gps
        + shift_cost
        + np.where(short > 0.0, config.undeliverable_penalty_gps + short, 0.0)
    )
    mask = np.asarray(gear_mask, dtype=bool)[:, [1, 0, 2]]
    cost = np.where(mask, cost, np.inf)
    return commands[np.argmin(cost, axis=1)].astype(np.int8)


@dataclass
class BaselineController:
    """The baseline as a :class:`controller.policy_api.PowertrainPolicy`."""

    spec: VehicleSpec = field(default_factory=VehicleSpec)
    """The controller's nominal vehicle."""
    config: BaselineConfig = field(default_factory=BaselineConfig)
    """Shift-cost tuning."""
    engine_map: EngineMap = field(default_factory=load_engine_map)
    """Fuel map the baseline optimises over (full knowledge, as in the paper)."""
    name: str = "baseline"

    def reset(self, num_vehicles: int) -> None:
        """The baseline is stateless."""

    def act(
        self, obs: np.ndarray, gear_mask: np.ndarray, signals: VehicleSignals
    ) -> tuple[np.ndarray, np.ndarray]:
        """Wheel torque from A_des and the fuel-optimal shift command."""
        obs = np.asarray(obs, dtype=np.float64)
        speed = obs[:, OBS_SPEED]
        accel_des = obs[:, OBS_ACCEL_DES]
        gear = np.rint(obs[:, OBS_GEAR]).astype(np.int64)
        torque = baseline_wheel_torque_nm(
            accel_des, speed, gear, signals.clutch_engaged, signals.grade_rad, self.spec
        )
        cmd = baseline_gear_command(
            speed,
            accel_des,
            signals.grade_rad,
            gear,
            gear_mask,
            self.spec,
            self.engine_map,
            self.config,
            shift_cost_gps=self._shift_costs_gps(),
        )
        return torque, cmd

    def _shift_costs_gps(self) -> np.ndarray | None:
        """Per-truck q_c overriding ``config.shift_cost_gps``; None = the config's (a sweep
        subclass drives one q_c per truck through this)."""
        return None
