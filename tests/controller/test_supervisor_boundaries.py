"""Boundaries the operator mutants of ``bench/mutation.py`` found untested: every ``Limits``
validation at its limit (accepted) and one step past it (refused), the hand-back predicate
field by field, and the XBR grid for on-grid demands. The behavioural thresholds (staleness,
speed window, shift timing, rates...) have their sweeps in test_supervisor.py."""

from __future__ import annotations

import dataclasses

import pytest
from test_supervisor import Drive

from controller.supervisor import (
    TORQUE_RANGE_PCT,
    TORQUE_RESOLUTION_PCT,
    XBR_MIN_MPS2,
    XBR_RESOLUTION_MPS2,
    Command,
    GearRequest,
    Limits,
    Mode,
    OverrideMode,
)

D = Limits()
POSITIVE = (
    "control_period_s", "eec1_period_s", "eec2_period_s", "etc1_period_s", "etc2_period_s",
    "ccvs1_period_s", "ebc1_period_s", "lfe1_period_s", "accs_period_s", "eec3_period_s",
    "rt_window_s", "rt_max_delta_pct", "rate_away_pct_per_s", "rate_toward_pct_per_s",
    "brake_apply_jerk_mps3", "brake_release_jerk_mps3", "final_drive_ratio", "wheel_radius_m",
    "policy_max_age_s", "policy_bad_window_s", "speed_mismatch_max_mps",
    "vehicle_speed_max_rate_kph_per_s",
)  # fmt: skip
NON_NEGATIVE = (
    "fallback_hold_s", "entry_hold_s", "soft_handback_max_s", "shift_dwell_s",
    "shift_ack_timeout_s", "shift_rpm_margin_rpm", "brake_pedal_pressed_pct",
    "xbr_max_accel_pedal_pct", "active_speed_min_kph",
)  # fmt: skip
COUNTS = (
    "counter_strikes_max", "wrong_dlc_consecutive_max", "send_failures_max",
    "policy_bad_consecutive_max", "policy_bad_window_max",
)  # fmt: skip


def ok(**kw) -> Limits:
    return Limits(**kw)


def refused(match: str, **kw) -> None:
    with pytest.raises(ValueError, match=match):
        Limits(**kw)


@pytest.mark.parametrize("name", POSITIVE)
def test_positive_fields_refuse_zero_and_accept_a_small_value(name):
    refused(f"Limits.{name} = 0", **{name: 0.0})
    refused(f"Limits.{name} = -", **{name: -1e-3})
    assert getattr(ok(**{name: 1e-3}), name) == 1e-3


def test_idle_speed_must_be_positive():
    refused("Limits.idle_speed_rpm = 0", idle_speed_rpm=0.0, shift_rpm_margin_rpm=0.0)
    assert ok(idle_speed_rpm=1e-3).idle_speed_rpm == 1e-3


@pytest.mark.parametrize("name", NON_NEGATIVE)
def test_non_negative_fields_accept_zero_and_refuse_below(name):
    assert getattr(ok(**{name: 0.0}), name) == 0.0
    refused(f"Limits.{name} = -", **{name: -1e-3})


@pytest.mark.parametrize("name", ("authority_up_pct", "authority_down_pct"))
def test_authority_accepts_zero_refuses_one_step_below(name):
    assert getattr(ok(**{name: 0.0}), name) == 0.0
    refused(f"Limits.{name} = -0.125", **{name: -TORQUE_RESOLUTION_PCT})


def test_non_finite_values_are_refused():
    refused("a finite number", control_period_s=float("inf"))
    refused("a finite number", stale_factor=float("nan"))


def test_stale_factor_and_invalid_hold_periods():
    assert ok(stale_factor=1.5, invalid_hold_periods=1.0).stale_factor == 1.5
    refused("Limits.stale_factor = 0.999", stale_factor=0.999, invalid_hold_periods=1.0)
    # invalid_hold_periods in [1, stale_factor)
    refused("invalid_hold_periods = 0.999", invalid_hold_periods=0.999)
    refused("invalid_hold_periods = 3.0", invalid_hold_periods=D.stale_factor)
    assert ok(invalid_hold_periods=2.999).invalid_hold_periods == 2.999
    # stale_factor exactly 1 is itself allowed; it only leaves no room for the hold
    refused(
        "invalid_hold_periods = 1.0: must be in \\[1, stale_factor=1.0\\)",
        stale_factor=1.0,
        invalid_hold_periods=1.0,
    )


def test_torque_fields_range_grid_and_order():
    lo, hi = TORQUE_RANGE_PCT
    r = TORQUE_RESOLUTION_PCT
    assert ok(torque_max_pct=hi).torque_max_pct == hi
    refused("torque_max_pct = 125.125", torque_max_pct=hi + r)
    assert ok(torque_min_pct=lo).torque_min_pct == lo
    refused("torque_min_pct = -125.125", torque_min_pct=lo - r)
    refused("multiple of the TSC1 resolution", torque_max_pct=99.9)
    # the grid tolerance is 1e-9 of a step, exclusive (r is a power of two: exact)
    refused("multiple of the TSC1 resolution", authority_up_pct=1e-9 * r)
    assert ok(authority_up_pct=0.5e-9 * r).authority_up_pct == 0.5e-9 * r
    assert ok(torque_max_pct=99.875).torque_max_pct == 99.875
    refused("torque_min_pct = 50.0: must be < torque_max_pct=50.0", torque_min_pct=50.0,
            torque_max_pct=50.0)  # fmt: skip
    assert ok(torque_min_pct=50.0, torque_max_pct=50.125).torque_min_pct == 50.0


def test_brake_minimum_within_the_xbr_range_and_negative():
    assert ok(brake_min_accel_mps2=XBR_MIN_MPS2).brake_min_accel_mps2 == XBR_MIN_MPS2
    refused("brake_min_accel_mps2", brake_min_accel_mps2=XBR_MIN_MPS2 - 0.001)
    refused("brake_min_accel_mps2 = 0", brake_min_accel_mps2=0.0)
    assert ok(brake_min_accel_mps2=-XBR_RESOLUTION_MPS2).brake_min_accel_mps2 < 0


def test_speed_window_order_and_plausibility():
    refused("active_speed_min_kph = 100.0: must be < active_speed_max_kph=100.0",
            active_speed_min_kph=100.0, active_speed_max_kph=100.0)  # fmt: skip
    assert ok(active_speed_min_kph=99.9, active_speed_max_kph=100.0).active_speed_min_kph == 99.9
    top = D.vehicle_speed_plausible_max_kph
    assert ok(active_speed_max_kph=top).active_speed_max_kph == top
    refused("active_speed_max_kph", active_speed_max_kph=top + 0.1)


def test_gear_ratios_non_empty_positive_strictly_decreasing():
    refused("gear_ratios = \\(\\)", gear_ratios=())
    refused("gear_ratios\\[1\\] = 2.0: must be < gear_ratios\\[0\\]=2.0", gear_ratios=(2.0, 2.0))
    refused("gear_ratios\\[1\\] = 0.0", gear_ratios=(2.0, 0.0))
    assert ok(gear_ratios=(2.0, 1.999)).n_gears == 2
    assert ok(gear_ratios=(1.0,)).n_gears == 1  # one gear is enough


def test_shift_margin_and_engine_speed_limits():
    # idle + margin < max - margin: equality refused, one rpm less accepted
    margin = (D.max_engine_speed_rpm - D.idle_speed_rpm) / 2
    refused("shift_rpm_margin_rpm", shift_rpm_margin_rpm=margin)
    assert ok(shift_rpm_margin_rpm=margin - 1).shift_rpm_margin_rpm == margin - 1
    top = D.engine_speed_plausible_max_rpm
    assert ok(max_engine_speed_rpm=top).max_engine_speed_rpm == top
    refused("max_engine_speed_rpm", max_engine_speed_rpm=top + 1)


@pytest.mark.parametrize("name", COUNTS)
def test_counts_are_integers_of_at_least_one(name):
    assert getattr(ok(**{name: 1}), name) == 1
    refused(f"Limits.{name} = 0", **{name: 0})
    refused(f"Limits.{name} = 1.0", **{name: 1.0})


def test_gear_plausible_min_at_most_zero():
    assert ok(gear_plausible_min=0).gear_plausible_min == 0
    refused("gear_plausible_min = 1", gear_plausible_min=1)


def test_the_defaults_are_valid_and_every_field_is_covered_here():
    Limits()  # the shipped defaults pass every check
    covered = {*POSITIVE, *NON_NEGATIVE, *COUNTS}
    numeric = {
        f.name
        for f in dataclasses.fields(Limits)
        if isinstance(getattr(D, f.name), (int, float)) and not isinstance(getattr(D, f.name), bool)
    }
    # the rest have their own test above (ranges, orders) or no constraint beyond finiteness
    others = {
        "stale_factor", "invalid_hold_periods", "torque_min_pct", "torque_max_pct",
        "authority_up_pct", "authority_down_pct", "brake_min_accel_mps2", "active_speed_max_kph",
        "vehicle_speed_plausible_max_kph", "engine_speed_plausible_max_rpm",
        "max_engine_speed_rpm", "idle_speed_rpm", "gear_plausible_min",
    }  # fmt: skip
    unconstrained = numeric - covered - others
    for name in sorted(unconstrained):
        refused(f"Limits.{name} = inf: must be a finite number", **{name: float("inf")})


def _command(**over) -> Command:
    base = dict(
        mode=Mode.ACTIVE,
        override_mode=OverrideMode.DISABLED,
        engine_torque_pct=None,
        brake_accel_mps2=None,
        gear_request=GearRequest.TAKE_NO_ACTION,
    )
    return Command(**{**base, **over})


def test_handback_needs_every_field_at_its_handback_value():
    assert _command().is_handback
    assert not _command(override_mode=OverrideMode.TORQUE_CONTROL).is_handback
    assert not _command(engine_torque_pct=50.0).is_handback
    assert not _command(brake_accel_mps2=-1.0).is_handback
    assert not _command(gear_request=GearRequest.HOLD).is_handback


@pytest.mark.parametrize("brake", [-0.5, -1.0, -1.5])
def test_an_on_grid_brake_demand_is_sent_exactly(brake):
    d = Drive(accel_pedal_pct=0.0, dt=0.1)
    d.engage()
    cmd, _ = d.run(2.0, brake=brake)  # long enough for the jerk limit
    assert cmd.mode is Mode.ACTIVE
    # on the 1/2048 grid already: sent as is, not a step towards 0 (the sweep in
    # test_supervisor.py allows one grid step either way)
    assert cmd.brake_accel_mps2 == brake
