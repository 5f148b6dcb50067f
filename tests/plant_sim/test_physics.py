"""Physics sanity of the kernel: coast-down, top speed, launch, limits, shifting, energy, fuel."""

from __future__ import annotations

import math

import numpy as np
import pytest
from plant_helpers import constant_cycle, make_vehicle

from controller.engine_map import load_engine_map
from controller.vehicle_spec import VehicleSpec
from plant_sim.dynamics import CLUTCH_CLOSED, CLUTCH_OPEN, CLUTCH_SLIPPING
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile

SPEC = VehicleSpec()
EMAP = load_engine_map()
A_ROLL = 9070 * 9.81 * 0.015


def _trapezoid(y: np.ndarray, dx: float) -> float:
    return float(np.sum(0.5 * (y[1:] + y[:-1])) * dx)


B_AERO = 0.5 * 1.2 * 0.8 * 7.71


def test_coast_down_matches_the_analytic_solution():
    veh = make_vehicle(constant_cycle(25.0), speed_mps=25.0, gear=10)
    m = SPEC.effective_mass_kg(10, True)
    veh.step(engine_nm=0.0, steps=200)  # 20 s, zero net engine torque, clutch closed
    t = 20.0
    k = math.sqrt(A_ROLL / B_AERO)
    expected = k * math.tan(math.atan(25.0 / k) - math.sqrt(A_ROLL * B_AERO) * t / m)
    assert veh.state["clutch_state"][0] == CLUTCH_CLOSED
    assert veh.state["speed_mps"][0] == pytest.approx(expected, rel=2e-4)
    assert veh.state["fuel_g"][0] > 0  # a zero-torque engine still burns fuel (not overrun)


def test_top_speed_in_tenth_gear_is_the_power_balance():
    veh = make_vehicle(constant_cycle(34.0, 1200.0), speed_mps=30.0, gear=10)
    veh.step(engine_nm=5000.0, steps=4000)  # full load for 400 s
    ratio = SPEC.drivetrain.total_ratio(10)

    def surplus(v: float) -> float:
        n = SPEC.drivetrain.engine_speed_rpm(v, 10)
        drive = float(EMAP.full_load_torque_nm(n)) * ratio * 0.9 / 0.498
        return drive - (A_ROLL + B_AERO * v * v)

    lo, hi = 25.0, 40.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if surplus(mid) > 0 else (lo, mid)
    v_final = veh.state["speed_mps"][0]
    assert v_final == pytest.approx(lo, rel=2e-3)
    assert 30.0 < v_final < 37.0  # ~124 km/h: the 220 kW engine's limit on the flat
    assert veh.state["engine_speed_rpm"][0] < 2600.0


def test_launch_slips_the_clutch_at_idle_then_locks():
    veh = make_vehicle("hudds")
    veh.step(engine_nm=300.0)
    st = veh.state[0]
    assert st["clutch_state"] == CLUTCH_SLIPPING
    assert st["engine_speed_rpm"] == 600.0
    m_open = SPEC.effective_mass_kg(1, False)
    expected_a = (300.0 * SPEC.drivetrain.total_ratio(1) * 0.9 / 0.498 - A_ROLL) / m_open
    assert st["accel_mps2"] == pytest.approx(expected_a, rel=1e-3)
    veh.step(engine_nm=300.0, steps=10)
    st = veh.state[0]
    assert st["speed_mps"] > SPEC.drivetrain.gear_idle_speed_mps()[0]
    assert st["clutch_state"] == CLUTCH_CLOSED
    assert st["engine_speed_rpm"] == pytest.approx(
        SPEC.drivetrain.engine_speed_rpm(st["speed_mps"], 1)
    )


def test_standstill_never_rolls_back():
    veh = make_vehicle("hudds")
    veh.step(engine_nm=0.0, brake_nm=-20000.0, steps=20)
    assert veh.state["speed_mps"][0] == 0.0 and veh.state["position_m"][0] == 0.0
    # idling at rest burns the map's idle fuel, nothing more
    assert veh.state["fuel_g"][0] == pytest.approx(0.17722222 * 2.0, rel=1e-6)
    uphill = make_vehicle("hudds", grade=GradeProfile.from_percent([0.0], [8.0]))
    uphill.step(engine_nm=50.0, steps=20)  # not enough to climb 8 %: the truck is held
    assert uphill.state["speed_mps"][0] == 0.0
    downhill = make_vehicle("hudds", grade=GradeProfile.from_percent([0.0], [-5.0]))
    downhill.step(engine_nm=0.0, steps=20)
    assert downhill.state["speed_mps"][0] > 0.5


def test_grade_adds_m_g_sin_psi():
    psi = math.atan(0.04)
    flat = make_vehicle(constant_cycle(15.0), speed_mps=15.0, gear=9)
    hill = make_vehicle(
        constant_cycle(15.0), grade=GradeProfile.from_percent([0.0], [4.0]), speed_mps=15.0, gear=9
    )
    flat.step(0.0)
    hill.step(0.0)
    m = SPEC.effective_mass_kg(9, True)
    extra = (9070 * 9.81 * (math.sin(psi) + 0.015 * (math.cos(psi) - 1.0))) / m
    assert flat.state["accel_mps2"][0] - hill.state["accel_mps2"][0] == pytest.approx(
        extra, rel=1e-3
    )


def test_engine_torque_is_limited_by_the_vehicle():
    veh = make_vehicle(constant_cycle(15.0), speed_mps=15.0, gear=8, n=3)
    veh.step(engine_nm=np.array([5000.0, -1000.0, 400.0]))
    st = veh.state
    n = st["engine_speed_rpm"]
    # torque is the last physics step's, speed the end of the period's: 10 ms apart
    assert st["engine_torque_nm"][0] == pytest.approx(
        float(EMAP.full_load_torque_nm(n[0])), rel=2e-3
    )
    assert st["engine_torque_nm"][1] == pytest.approx(
        float(EMAP.motoring_torque_nm(n[1])), rel=2e-3
    )
    assert st["engine_torque_nm"][2] == 400.0
    assert st["fuel_rate_gps"][1] == 0.0  # overrun: fuel cut-off
    big_brake = make_vehicle(constant_cycle(15.0), speed_mps=15.0, gear=8)
    big_brake.step(engine_nm=0.0, brake_nm=-1e7)
    assert big_brake.state["brake_torque_nm"][0] == pytest.approx(
        -PlantParams().max_brake_torque_nm
    )


def test_a_shift_interrupts_torque_for_its_duration_and_locks_out_the_next():
    params = PlantParams()
    veh = make_vehicle(constant_cycle(15.0), speed_mps=15.0, gear=8)
    veh.step(engine_nm=800.0, gear_req=1)
    st = veh.state[0]
    assert st["target_gear"] == 9 and st["gear"] == 8 and st["clutch_state"] == CLUTCH_OPEN
    assert st["engine_torque_nm"] == 0.0 and st["accel_mps2"] < 0  # no drive while shifting
    assert st["shifts"] == 1
    steps_left = round(params.shift_duration_s / params.control_period_s) - 1
    veh.step(engine_nm=800.0, steps=steps_left)
    st = veh.state[0]
    assert st["gear"] == 9 and st["clutch_state"] == CLUTCH_CLOSED
    assert st["engine_speed_rpm"] == pytest.approx(
        SPEC.drivetrain.engine_speed_rpm(st["speed_mps"], 9)
    )
    # within the dwell after the shift a new request is refused and counted
    veh.step(engine_nm=800.0, gear_req=1)
    assert veh.state["overrides"][0] == 1 and veh.state["shift_overridden"][0] == 1
    assert veh.state["target_gear"][0] == 9
    lockout = round(params.min_shift_interval_s / params.control_period_s)
    veh.step(engine_nm=800.0, steps=lockout)
    veh.step(engine_nm=800.0, gear_req=1)
    assert veh.state["target_gear"][0] == 10 and veh.state["shifts"][0] == 2


def test_infeasible_requests_are_overridden_and_counted():
    veh = make_vehicle("hudds")  # at rest in first gear
    veh.step(engine_nm=0.0, gear_req=1)  # upshift below idle speed
    veh.step(engine_nm=0.0, gear_req=-1)  # no gear below first
    st = veh.state[0]
    assert st["overrides"] == 2 and st["shifts"] == 0 and st["gear"] == 1


def test_energy_balance_over_an_acceleration():
    veh = make_vehicle(constant_cycle(30.0), speed_mps=12.0, gear=8)
    m = SPEC.effective_mass_kg(8, True)
    speeds = [12.0]
    for _ in range(150):
        veh.step(engine_nm=600.0)
        speeds.append(veh.state["speed_mps"][0])
    v = np.array(speeds)
    dt = 0.1
    ratio = SPEC.drivetrain.total_ratio(8)
    omega_wheel = v / 0.498
    wheel_work = _trapezoid(600.0 * ratio * 0.9 * omega_wheel, dx=dt)
    resist_work = _trapezoid((A_ROLL + B_AERO * v**2) * v, dx=dt)
    kinetic = 0.5 * m * (v[-1] ** 2 - v[0] ** 2)
    assert wheel_work == pytest.approx(kinetic + resist_work, rel=2e-3)
    # fuel: the map's rate along the way, integrated; BSFC in the engine's plausible range
    n = SPEC.drivetrain.engine_speed_rpm(v, 8)
    fuel_expected = _trapezoid(EMAP.fuel_rate_gps(n, np.full_like(n, 600.0)), dx=dt)
    assert veh.state["fuel_g"][0] == pytest.approx(fuel_expected, rel=3e-3)
    engine_kwh = _trapezoid(600.0 * n / 60 * 2 * np.pi, dx=dt) / 3.6e6
    assert 190.0 < veh.state["fuel_g"][0] / engine_kwh < 260.0
