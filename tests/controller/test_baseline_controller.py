"""The paper's baseline: direct A_des -> torque conversion and fuel-optimal shifting."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.baseline import (
    BaselineConfig,
    BaselineConfigError,
    BaselineController,
    baseline_gear_command,
    baseline_wheel_torque_nm,
    evaluate_gears,
)
from controller.engine_map import load_engine_map
from controller.policy_api import PowertrainPolicy, VehicleSignals
from controller.vehicle_spec import VehicleSpec

SPEC = VehicleSpec()
EMAP = load_engine_map()
ALL = np.ones((1, 3), dtype=bool)
DEFAULT = BaselineConfig()


def _cmd(speed, accel, gear, mask=ALL, config=DEFAULT):
    return int(
        baseline_gear_command(
            np.array([speed]), np.array([accel]), np.zeros(1), np.array([gear]), mask, SPEC, EMAP,
            config,
        )[0]
    )  # fmt: skip


def test_torque_is_inverse_dynamics_with_road_load():
    t = baseline_wheel_torque_nm(
        np.array([0.5]), np.array([10.0]), np.array([6]), np.array([True]), np.zeros(1), SPEC
    )
    m_eff = SPEC.effective_mass_kg(6, True)
    expected = 0.498 * (m_eff * 0.5 + 9070 * 9.81 * 0.015 + 0.5 * 1.2 * 0.8 * 7.71 * 100)
    assert t[0] == pytest.approx(expected)


def test_no_drive_torque_at_standstill_without_demand():
    t = baseline_wheel_torque_nm(
        np.array([0.0, -0.5, 0.2]), np.zeros(3), np.ones(3, int), np.zeros(3, bool), np.zeros(3),
        SPEC,
    )  # fmt: skip
    assert t[0] == 0.0
    assert t[1] < 0.0  # brakes only
    assert t[2] > 0.498 * 9070 * 9.81 * 0.015  # launch: rolling resistance compensated too


def test_upshifts_in_cruise_when_the_higher_gear_burns_less():
    # 15 m/s: 8th at 1682 rpm, 9th at 1245 rpm
    opt = evaluate_gears(np.array([15.0]), np.zeros(1), np.zeros(1), np.array([[8, 9]]), SPEC, EMAP)
    assert opt.fuel_rate_gps[0, 1] + 0.08 < opt.fuel_rate_gps[0, 0]
    assert _cmd(15.0, 0.0, 8) == 1


def test_downshifts_when_the_gear_cannot_deliver_the_demand():
    opt = evaluate_gears(np.array([15.0]), np.ones(1), np.zeros(1), np.array([[10]]), SPEC, EMAP)
    assert opt.shortfall_wheel_torque_nm[0, 0] > 0
    assert _cmd(15.0, 1.0, 10) == -1


def test_braking_holds_with_the_shift_penalty_and_downshifts_with_the_signed_cost():
    assert _cmd(15.0, -2.0, 9) == 0
    signed = BaselineConfig(shift_cost_mode="signed")
    assert _cmd(15.0, -2.0, 9, config=signed) == -1


def test_a_large_shift_cost_suppresses_fuel_shifts_but_not_necessary_ones():
    lazy = BaselineConfig(shift_cost_gps=100.0)
    assert _cmd(15.0, 0.0, 8, config=lazy) == 0
    assert _cmd(15.0, 1.0, 10, config=lazy) == -1  # undeliverable wins over any shift cost


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.0, 35.0),
    st.floats(-8.0, 2.0),
    st.integers(1, 10),
    st.booleans(),
    st.booleans(),
)
def test_never_commands_a_masked_shift(speed, accel, gear, down_ok, up_ok):
    mask = np.array([[down_ok, True, up_ok]])
    u = _cmd(speed, accel, gear, mask)
    assert mask[0, u + 1]


def test_policy_protocol_and_signals():
    ctrl = BaselineController()
    assert isinstance(ctrl, PowertrainPolicy)
    obs = np.array([[15.0, 0.0, 0.0, 8.0], [15.0, 0.0, 1.0, 10.0]])
    torque, cmd = ctrl.act(obs, np.ones((2, 3), bool), VehicleSignals.flat_steady(2))
    assert torque.shape == (2,) and cmd.dtype == np.int8
    assert cmd.tolist() == [1, -1]


def test_config_validation():
    with pytest.raises(BaselineConfigError, match="shift_cost_mode"):
        BaselineConfig(shift_cost_mode="both")
    with pytest.raises(BaselineConfigError, match="shift_cost_gps"):
        BaselineConfig(shift_cost_gps=-1.0)
