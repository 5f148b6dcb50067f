"""From the policy's wheel torque T_t to the actuators: engine torque and service brakes.

The paper: "The negative torque is distributed first by applying the maximum engine braking
allowed and the remaining torque is applied by the service brake system to the wheels." On CAN
that is a TSC1 engine torque request plus an XBR external acceleration demand; in process the
plant applies the same two numbers. Both paths call these functions, so they agree.

Driveline losses always oppose the power flow:

* driving (engine torque >= 0): ``T_wheel = T_engine * i * eta``;
* engine braking (engine torque < 0): ``T_wheel = T_engine * i / eta`` (the wheels must supply
  the losses too, so engine braking is slightly stronger at the wheels than at the flywheel).

``i`` is gearbox x final drive of the engaged gear. With the clutch open (shift in process) or
slipping (launch below the gear's idle speed) the engine cannot brake the wheels, so all
negative torque goes to the service brakes.

XBR carries an acceleration, not a torque: the brake part is converted with the controller's
*nominal* mass, ``a = T_brake / (r_w * m_nominal)``, and the plant converts it back with the same
nominal mass (a brake system calibrated for the nominal vehicle). A heavier real truck therefore
decelerates less than demanded, as a real one would.

All functions are pure, elementwise and numba-compatible (the plant's kernel compiles them).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from controller.drivetrain import RAD_S_TO_RPM, kinematic_engine_speed_rpm
from controller.engine_map import EngineMap
from controller.floats import np_maximum, np_minimum
from controller.vehicle_spec import VehicleSpec


class ActuatorSplit(NamedTuple):
    """Result of :func:`wheel_torque_to_actuators` (arrays ``[N]``)."""

    engine_torque_nm: np.ndarray
    """Engine torque request (net, flywheel), TSC1."""
    brake_torque_nm: np.ndarray
    """Service-brake wheel torque, <= 0."""
    xbr_accel_mps2: np.ndarray
    """The brake part as XBR external acceleration demand, <= 0 (m/s²)."""


def split_wheel_torque(
    wheel_torque_nm,
    total_ratio,
    motoring_torque_nm,
    driveline_efficiency: float,
    engine_brake_available,
):
    """Split a wheel torque into (engine torque request, service-brake wheel torque).

    ``motoring_torque_nm`` (< 0) is the engine's drag at its current speed, i.e. the most
    engine braking available; ``engine_brake_available`` (0/1 or bool) is false while the
    clutch is open or slipping. Positive wheel torque is all engine. For negative wheel torque
    the engine takes as much as it can, up to the motoring torque, and the brakes the rest.
    """
    positive = np.maximum(wheel_torque_nm, 0.0)
    negative = np.minimum(wheel_torque_nm, 0.0)
    engine_brake_capacity = (
        np.minimum(motoring_torque_nm, 0.0) * total_ratio / driveline_efficiency
    ) * engine_brake_available
    engine_negative = np.maximum(negative, engine_brake_capacity)
    brake = negative - engine_negative
    engine = (
        positive / (total_ratio * driveline_efficiency)
        + engine_negative * driveline_efficiency / total_ratio
    )
    return engine, brake


def engine_to_wheel_torque(engine_torque_nm, total_ratio, driveline_efficiency: float):
    """Wheel torque produced by an engine torque through the closed driveline (inverse of the
    engine part of :func:`split_wheel_torque`)."""
    return (
        np.maximum(engine_torque_nm, 0.0) * total_ratio * driveline_efficiency
        + np.minimum(engine_torque_nm, 0.0) * total_ratio / driveline_efficiency
    )


def brake_torque_to_xbr_accel(brake_torque_nm, nominal_mass_kg: float, wheel_radius_m: float):
    """Service-brake wheel torque (<= 0) -> XBR external acceleration demand (m/s², <= 0)."""
    return np.minimum(brake_torque_nm, 0.0) / (wheel_radius_m * nominal_mass_kg)


def xbr_accel_to_brake_torque(xbr_accel_mps2, nominal_mass_kg: float, wheel_radius_m: float):
    """XBR external acceleration demand (m/s²) -> service-brake wheel torque (<= 0).

    Positive demands (XBR can ask for acceleration) are not brake requests and give 0.
    """
    return np.minimum(xbr_accel_mps2, 0.0) * wheel_radius_m * nominal_mass_kg


def wheel_torque_to_actuators(
    wheel_torque_nm: np.ndarray,
    speed_mps: np.ndarray,
    gear: np.ndarray,
    clutch_engaged: np.ndarray,
    spec: VehicleSpec,
    engine_map: EngineMap,
) -> ActuatorSplit:
    """The controller's conversion for a batch: engine request, brake torque and XBR demand.

    ``clutch_engaged`` is false during a shift and during launch slip (from ETC1 on the bus).
    The engine speed used for the motoring torque is the kinematic one (the engine is at idle
    while slipping, where engine braking is unavailable anyway).
    """
    dt = spec.drivetrain
    ratio = dt.total_ratio(gear)
    engine_speed = np.maximum(
        kinematic_engine_speed_rpm(np.asarray(speed_mps, np.float64), ratio, dt.wheel_radius_m),
        dt.idle_speed_rpm,
    )
    engine, brake = split_wheel_torque(
        np.asarray(wheel_torque_nm, np.float64),
        ratio,
        engine_map.motoring_torque_nm(engine_speed),
        dt.driveline_efficiency,
        np.asarray(clutch_engaged, dtype=np.float64),
    )
    xbr = brake_torque_to_xbr_accel(brake, spec.mass_kg, dt.wheel_radius_m)
    return ActuatorSplit(engine, brake, xbr)


def wheel_torque_to_actuators_one(
    wheel_torque_nm: float,
    speed_mps: float,
    gear: int,
    clutch_engaged: bool,
    spec: VehicleSpec,
    engine_map: EngineMap,
) -> tuple[float, float]:
    """(engine torque request N m, XBR demand m/s^2) of :func:`wheel_torque_to_actuators` for
    one vehicle in plain floats: the controller's per-cycle call, where numpy's per-call
    overhead dominated. The same operations in the same order, with numpy's max/min semantics
    (:mod:`controller.floats`), so bit-identical, NaN and signed zeros included.
    """
    dt = spec.drivetrain
    ratios = dt.total_ratio_floats
    ratio = ratios[min(max(gear, 1), len(ratios)) - 1]  # integers: no tie or NaN corner
    engine_speed = np_maximum(
        speed_mps / dt.wheel_radius_m * ratio * RAD_S_TO_RPM, dt.idle_speed_rpm
    )
    motoring = engine_map.motoring_torque_one(engine_speed)
    eta = dt.driveline_efficiency
    positive = np_maximum(wheel_torque_nm, 0.0)
    negative = np_minimum(wheel_torque_nm, 0.0)
    capacity = (np_minimum(motoring, 0.0) * ratio / eta) * (1.0 if clutch_engaged else 0.0)
    engine_negative = np_maximum(negative, capacity)
    brake = negative - engine_negative
    engine = positive / (ratio * eta) + engine_negative * eta / ratio
    return engine, np_minimum(brake, 0.0) / (dt.wheel_radius_m * spec.mass_kg)
