"""Wheel torque -> engine torque + service brakes, and the XBR conversion."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.actuation import (
    brake_torque_to_xbr_accel,
    engine_to_wheel_torque,
    split_wheel_torque,
    wheel_torque_to_actuators,
    xbr_accel_to_brake_torque,
)
from controller.engine_map import load_engine_map
from controller.vehicle_spec import VehicleSpec

RATIO = 6.06 * 4.33
ETA = 0.9
MOT = -80.0


def test_positive_torque_is_all_engine():
    engine, brake = split_wheel_torque(5000.0, RATIO, MOT, ETA, 1.0)
    assert brake == 0.0
    assert engine == pytest.approx(5000.0 / (RATIO * ETA))


def test_negative_torque_goes_to_engine_braking_first_then_brakes():
    capacity = MOT * RATIO / ETA  # wheel torque of full engine braking
    small = capacity / 2
    engine, brake = split_wheel_torque(small, RATIO, MOT, ETA, 1.0)
    assert brake == 0.0 and engine == pytest.approx(MOT / 2)
    engine, brake = split_wheel_torque(3 * capacity, RATIO, MOT, ETA, 1.0)
    assert engine == pytest.approx(MOT)
    assert brake == pytest.approx(2 * capacity)


def test_open_clutch_sends_all_negative_torque_to_the_brakes():
    engine, brake = split_wheel_torque(-3000.0, RATIO, MOT, ETA, 0.0)
    assert engine == 0.0 and brake == -3000.0


@given(
    st.floats(-60000, 60000),
    st.floats(5.0, 60.0),
    st.floats(-150.0, -20.0),
)
def test_split_recombines_to_the_request(wheel, ratio, mot):
    engine, brake = split_wheel_torque(wheel, ratio, mot, ETA, 1.0)
    assert brake <= 0.0
    assert engine >= mot - 1e-9
    assert engine_to_wheel_torque(engine, ratio, ETA) + brake == pytest.approx(wheel, abs=1e-6)


def test_xbr_round_trip_and_sign():
    a = brake_torque_to_xbr_accel(-4518.0, 9070.0, 0.498)
    assert a == pytest.approx(-4518.0 / (0.498 * 9070.0))
    assert xbr_accel_to_brake_torque(a, 9070.0, 0.498) == pytest.approx(-4518.0)
    assert brake_torque_to_xbr_accel(100.0, 9070.0, 0.498) == 0.0
    assert xbr_accel_to_brake_torque(1.0, 9070.0, 0.498) == 0.0


def test_batch_conversion_uses_gear_speed_and_clutch():
    spec = VehicleSpec()
    emap = load_engine_map()
    v = np.array([10.0, 10.0, 0.0])
    gear = np.array([6, 6, 1])
    engaged = np.array([True, False, False])
    out = wheel_torque_to_actuators(np.full(3, -4000.0), v, gear, engaged, spec, emap)
    n = spec.drivetrain.engine_speed_rpm(10.0, 6)
    cap = float(emap.motoring_torque_nm(n)) * spec.drivetrain.total_ratio(6) / 0.9
    assert out.engine_torque_nm[0] == pytest.approx(float(emap.motoring_torque_nm(n)))
    assert out.brake_torque_nm[0] == pytest.approx(-4000.0 - cap)
    assert out.engine_torque_nm[1] == 0.0 and out.brake_torque_nm[1] == -4000.0
    np.testing.assert_allclose(out.xbr_accel_mps2, out.brake_torque_nm / (0.498 * 9070.0))
