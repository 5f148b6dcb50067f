"""Thresholds and conditions the operator mutants of ``bench/mutation.py`` left alive after
test_supervisor.py and test_supervisor_boundaries.py: each test pins one comparison or one
``and``/``or`` by its behaviour, at the limit, one step inside and one step outside where the
limit is a number. The helpers are the ones test_supervisor.py drives the real supervisor with.
"""

from __future__ import annotations

import math

import pytest
from test_supervisor import AGE_S, LIMITS, Drive, make_inputs, shaft_rpm_at, torque_of

from controller.supervisor import (
    TORQUE_RESOLUTION_PCT,
    XBR_RESOLUTION_MPS2,
    Command,
    GearRequest,
    Limits,
    Mode,
    OverrideMode,
    PolicyProposal,
    Reading,
    SignalStatus,
    envelope_violations,
    shift_block_reason,
    step,
)
from controller.supervisor.enums import EPS, TORQUE_RANGE_PCT, XBR_MIN_MPS2
from controller.supervisor.health import proposal_problem
from controller.supervisor.signals import SIGNAL_INDEX, SIGNALS, plausible


def test_with_brake_kept_active_an_idle_brake_does_not_take_authority():
    # brake_hands_back off: only a driver who brakes loses the upward authority and our XBR
    lim = Limits(brake_hands_back=False)
    d = Drive(limits=lim, accel_pedal_pct=0.0)
    d.engage()
    cmd, _ = d.run(0.5, torque=60.0)
    assert d.mode is Mode.ACTIVE
    assert torque_of(cmd) == 60.0
    cmd, _ = d.run(0.5, torque=50.0, brake=-1.0)
    assert cmd.brake_accel_mps2 == -1.0
    assert LIMITS.brake_hands_back  # the default hands back instead (test_supervisor.py)


def test_with_brake_kept_active_a_held_brake_sample_still_counts_as_braking():
    # one bad CCVS1 sample while the driver brakes: the held brake switch (not the fresh
    # value, which is missing) must keep the authority at the driver's demand and XBR off
    d = Drive(limits=Limits(brake_hands_back=False), accel_pedal_pct=0.0)
    d.engage()
    braking = {"brake_switch": 1.0, "brake_pedal_pct": 0.0}
    cmd, _ = d.run(0.3, torque=60.0, brake=-1.0, **braking)
    assert torque_of(cmd) == 50.0 and cmd.brake_accel_mps2 is None
    bad = Reading(math.nan, AGE_S, SignalStatus.ERROR)
    cmd, reason = d.tick(torque=60.0, brake=-1.0, brake_switch=bad, brake_pedal_pct=0.0)
    assert d.mode is Mode.ACTIVE, reason  # held for one sample: still active
    assert d.state.stats.held_samples >= 1
    assert torque_of(cmd) == 50.0
    assert cmd.brake_accel_mps2 is None


@pytest.mark.parametrize(
    ("max_available", "sent"),
    [
        (45.125 - EPS / 2, 45.125),  # inside the float tolerance: the grid point itself
        (45.125 - EPS, 45.125),  # exactly at the tolerance: still the grid point
        (45.125 - 2 * EPS, 45.0),  # outside: one grid step below, never above the limit
    ],
)
def test_a_band_top_within_float_noise_of_a_grid_point_keeps_that_point(max_available, sent):
    # the request is rounded up towards the driver (50 %) and lands on 45.125; it is above
    # the band top (max available) only by float noise up to EPS, so it stays
    d = Drive(max_available_pct=Reading(max_available, AGE_S))
    d.engage()
    cmd, _ = d.run(0.5, torque=48.0)
    assert torque_of(cmd) == sent


# --- envelope_violations at its tolerances ------------------------------------------------------


def _active(torque: float, brake: float | None = None) -> Command:
    return Command(
        mode=Mode.ACTIVE,
        override_mode=OverrideMode.TORQUE_CONTROL,
        engine_torque_pct=torque,
        brake_accel_mps2=brake,
        gear_request=GearRequest.TAKE_NO_ACTION,
    )


def _violations(cmd: Command, **over) -> tuple[str, ...]:
    return envelope_violations(cmd, make_inputs(1.0, eco_enable=True, **over), LIMITS)


def test_envelope_brake_range_is_checked_for_finite_demands():
    released = {"accel_pedal_pct": 0.0}
    assert _violations(_active(50.0, LIMITS.brake_min_accel_mps2), **released) == ()
    too_strong = LIMITS.brake_min_accel_mps2 - XBR_RESOLUTION_MPS2
    assert any("outside" in v for v in _violations(_active(50.0, too_strong), **released))
    assert any("outside" in v for v in _violations(_active(50.0, 0.0), **released))


def test_envelope_grid_tolerance_is_one_millionth_of_a_step():
    released = {"accel_pedal_pct": 0.0}
    # exactly 1e-6 of a step off the grid (powers of two: exact in binary) is on it; 2e-6 not
    assert _violations(_active(50.0, -1e-6 * XBR_RESOLUTION_MPS2), **released) == ()
    off = _violations(_active(50.0, -1.0 - 2e-6 * XBR_RESOLUTION_MPS2), **released)
    assert any("not on the XBR grid" in v for v in off)
    at_zero = {"driver_demand_pct": 0.0}
    assert _violations(_active(1e-6 * TORQUE_RESOLUTION_PCT), **at_zero) == ()
    off = _violations(_active(2e-6 * TORQUE_RESOLUTION_PCT), **at_zero)
    assert any("grid" in v for v in off)


def test_envelope_absolute_torque_limits_tolerate_exactly_eps():
    lo, hi = LIMITS.torque_min_pct, LIMITS.torque_max_pct
    assert _violations(_active(lo - EPS), driver_demand_pct=0.0) == ()
    assert any("outside [" in v for v in _violations(_active(lo - 2 * EPS), driver_demand_pct=0.0))
    assert _violations(_active(hi + EPS), driver_demand_pct=80.0) == ()
    assert any("outside [" in v for v in _violations(_active(hi + 2 * EPS), driver_demand_pct=80.0))


def test_envelope_authority_band_tolerates_exactly_eps():
    # driver 50 %: the band is [10, 70]
    assert _violations(_active(70.0 + EPS)) == ()
    assert any("outside band" in v for v in _violations(_active(70.0 + 2 * EPS)))
    assert _violations(_active(10.0 - EPS)) == ()
    assert any("outside band" in v for v in _violations(_active(10.0 - 2 * EPS)))


def test_envelope_brake_minimum_tolerates_exactly_eps():
    # EPS beyond the minimum is off the XBR grid (EPS is 2e-6 of a step) but not out of range
    at = _violations(_active(50.0, LIMITS.brake_min_accel_mps2 - EPS), accel_pedal_pct=0.0)
    assert any("not on the XBR grid" in v for v in at)
    assert not any("outside" in v for v in at)


def test_envelope_max_available_tolerates_exactly_eps():
    ma = {"max_available_pct": 60.0}
    assert _violations(_active(60.0 + EPS), **ma) == ()
    assert any("above max available" in v for v in _violations(_active(60.0 + 2 * EPS), **ma))


# --- the torque request ----------------------------------------------------------------------


def test_at_zero_offset_an_off_grid_driver_demand_is_rounded_down():
    # the policy asks for exactly the driver's demand: the grid point below it is sent, never
    # the one above (no torque the driver did not ask for)
    d = Drive(driver_demand_pct=50.06)
    d.engage()
    cmd, _ = d.run(0.2, torque=50.06)
    assert torque_of(cmd) == 50.0


def test_the_clamp_counter_counts_only_proposals_outside_the_band():
    d = Drive()
    d.engage()
    d.run(0.5, torque=60.0)  # inside the band
    assert d.state.stats.torque_clamps == 0
    _, reason = d.tick(torque=70.125)  # one grid step above driver + 20
    assert d.state.stats.torque_clamps == 1
    assert "torque 70.125 % clamped to [10, 70]" in reason


def test_a_proposal_exactly_eps_outside_the_band_is_not_a_clamp():
    # driver 0 % and max available 0 %: the band is [0, 0]; EPS above it is float noise
    d = Drive(driver_demand_pct=0.0, max_available_pct=Reading(0.0, AGE_S))
    d.engage()
    d.run(0.2, torque=EPS)
    assert d.state.stats.torque_clamps == 0
    _, reason = d.tick(torque=2 * EPS)
    assert d.state.stats.torque_clamps == 1 and "clamped" in reason


def test_the_real_time_window_rolls_over_at_exactly_its_length():
    # 125 ms calls (exact in binary): the 250 ms window ends on the second call after its start
    fast = Limits(rate_away_pct_per_s=1000.0)  # the window is the binding limit
    d = Drive(limits=fast, dt=0.125)
    d.engage()
    offsets = [torque_of(d.tick(torque=10.0)[0]) - 50.0 for _ in range(4)]
    # window from entry: -15 at most; it rolls over on the second call (at exactly 0.25 s),
    # so the third call may go 15 further
    assert offsets == [-15.0, -15.0, -30.0, -30.0]


def test_a_soft_handback_releases_the_brake_at_the_release_jerk():
    d = Drive(accel_pedal_pct=0.0)
    d.engage()
    cmd, _ = d.run(1.0, brake=-1.0)
    assert cmd.brake_accel_mps2 == -1.0
    d.enable = False
    cmd, _ = d.tick(brake=-1.0)
    assert d.mode is Mode.ACTIVE  # the hand-back waits for the brake to be released
    step_mps2 = LIMITS.brake_release_jerk_mps3 * d.dt
    # one release step (rounded towards less braking on the XBR grid)
    assert -1.0 + step_mps2 <= cmd.brake_accel_mps2 < -1.0 + step_mps2 + XBR_RESOLUTION_MPS2
    brakes = [cmd.brake_accel_mps2]
    while d.mode is Mode.ACTIVE:
        cmd, reason = d.tick(brake=-1.0)
        brakes.append(cmd.brake_accel_mps2)
    assert "soft hand-back complete" in reason
    applied = brakes[:-1]
    assert brakes[-1] is None and applied == sorted(applied)  # released, never re-applied
    # 1 m/s^2 at 0.05 per call, each rounded towards 0: 19 calls with a demand, then 0
    assert len(applied) == round(1.0 / step_mps2) - 1


def test_a_soft_handback_completes_at_the_band_point_nearest_the_driver():
    # max available 40 % below the driver's 50 %: the nearest the request can get is 40 %
    d = Drive(max_available_pct=Reading(40.0, AGE_S))
    d.engage()
    cmd, _ = d.run(0.2)
    assert torque_of(cmd) == 40.0
    d.enable = False
    cmd, reason = d.tick()
    assert d.mode is Mode.PASSIVE and "soft hand-back complete" in reason


@pytest.mark.parametrize("torque", TORQUE_RANGE_PCT)
def test_proposal_torque_range_includes_its_ends(torque):
    assert proposal_problem(PolicyProposal(torque, 0.0, 0, 1, 0.0)) is None
    beyond = torque + (TORQUE_RESOLUTION_PCT if torque > 0 else -TORQUE_RESOLUTION_PCT)
    assert "outside the J1939 range" in proposal_problem(PolicyProposal(beyond, 0.0, 0, 1, 0.0))


@pytest.mark.parametrize("brake", [XBR_MIN_MPS2, 0.0])
def test_proposal_brake_range_includes_its_ends(brake):
    assert proposal_problem(PolicyProposal(50.0, brake, 0, 1, 0.0)) is None
    beyond = brake + (XBR_RESOLUTION_MPS2 if brake == 0.0 else -XBR_RESOLUTION_MPS2)
    assert "brake demand" in proposal_problem(PolicyProposal(50.0, beyond, 0, 1, 0.0))


# --- policy output timing ----------------------------------------------------------------------


@pytest.mark.parametrize(("age", "fresh"), [(0.125, True), (0.25, True), (0.375, False)])
def test_a_proposal_exactly_at_the_maximum_age_is_still_fresh(age, fresh):
    # 0.25 s limit and 0.125 s steps: the ages are exact in binary, so "at the limit" is exact
    d = Drive(limits=Limits(policy_max_age_s=0.25), dt=0.125)
    d.engage()
    t = d.t + d.dt
    d.tick(proposal=PolicyProposal(55.0, 0.0, 0, 10_000, t - age))
    assert (d.mode is Mode.ACTIVE) is fresh


def test_an_invalid_output_exactly_one_window_old_no_longer_counts():
    # five invalid outputs, the first exactly policy_bad_window_s (1 s) before the fifth: only
    # four are within the window, so no FAULT (one step inside: test_supervisor.py row 6)
    d = Drive(dt=0.125)
    d.engage()
    for _ in range(4):
        d.tick(torque=math.nan)
        d.tick(torque=55.0)
    d.tick(torque=math.nan)
    assert d.state.stats.policy_violations == 5
    assert d.mode is Mode.ACTIVE
    d.tick(torque=55.0)
    d.tick(torque=math.nan)  # 4 within the last second again (1.0 s after the second)
    assert d.mode is Mode.ACTIVE


# --- the clock path and the FALLBACK reason ------------------------------------------------------


def test_a_clock_fault_with_the_bus_lost_requests_exit_and_the_request_stays():
    d = Drive()
    d.engage()
    back = make_inputs(d.t - 0.001, eco_enable=True, bus_lost=True)
    state, cmd, _ = step(d.state, back, None, LIMITS)
    assert cmd.exit_requested and state.exit_requested
    # a later clock fault without bus loss keeps the request (latched)
    state, cmd, _ = step(state, make_inputs(math.nan, eco_enable=True), None, LIMITS)
    assert cmd.exit_requested
    # and without either, no exit is requested
    d2 = Drive()
    d2.engage()
    _, cmd, _ = step(d2.state, make_inputs(math.nan, eco_enable=True), None, LIMITS)
    assert not cmd.exit_requested


def test_fallback_over_is_said_once_when_fallback_ends():
    d = Drive()
    d.engage()
    d.tick(loop_overrun=True)  # R-hard: FALLBACK
    assert d.mode is Mode.FALLBACK
    reasons = []
    while d.mode is Mode.FALLBACK:
        reasons.append(d.tick()[1])
    assert all("fallback over" not in r for r in reasons[:-1])
    assert reasons[-1].startswith("PASSIVE: fallback over; ")
    assert "fallback over" not in d.tick()[1]  # PASSIVE stays PASSIVE: not said again


def test_fallback_ends_at_exactly_fallback_hold_s():
    # 0.125 s steps and a 0.25 s hold: FALLBACK for the two calls before 0.25 s, PASSIVE at it
    d = Drive(limits=Limits(fallback_hold_s=0.25), dt=0.125)
    d.engage()
    d.tick(loop_overrun=True)
    modes = [d.tick()[0].mode for _ in range(2)]
    assert modes == [Mode.FALLBACK, Mode.PASSIVE]


def test_two_calls_at_the_same_instant_are_not_a_clock_fault():
    d = Drive()
    d.engage()
    d.tick(torque=55.0)
    cmd, reason = d.tick(dt=0.0, torque=55.0)
    assert d.mode is Mode.ACTIVE and "clock" not in reason
    assert torque_of(cmd) > 50.0


def test_the_soft_handback_reason_says_why():
    d = Drive()
    d.engage()
    d.run(0.2, torque=60.0)
    d.enable = False
    _, reason = d.tick(torque=60.0)
    assert "soft hand-back (eco switched off)" in reason
    d.enable = True  # switched on again during the ramp: the ramp goes on
    _, reason = d.tick(torque=60.0)
    assert d.mode is Mode.ACTIVE and "soft hand-back (in progress)" in reason


def test_first_and_top_gear_are_forward_gears():
    lim = Limits(shift_rpm_margin_rpm=0.0)
    # 1st -> 2nd at 1500 rpm in 2nd; 10th -> 9th at 1500 rpm in 9th
    assert shift_block_reason(+1, 1.0, False, 1500.0 / lim.gear_ratios[1], None, lim) is None
    top = float(lim.n_gears)
    assert shift_block_reason(-1, top, False, 1500.0 / lim.gear_ratios[-2], None, lim) is None
    # and both may be shifted into: 2nd -> 1st, 9th -> 10th
    assert shift_block_reason(-1, 2.0, False, 1500.0 / lim.gear_ratios[0], None, lim) is None
    assert shift_block_reason(+1, top - 1, False, 1500.0 / lim.gear_ratios[-1], None, lim) is None


def test_a_shift_request_is_repeated_until_exactly_the_ack_timeout():
    # 0.125 s steps (exact): still requested at exactly shift_ack_timeout_s (0.5 s), then dropped
    d = Drive(dt=0.125)
    d.engage()
    cmd, _ = d.tick(gear=1)
    assert cmd.gear_request is GearRequest.UPSHIFT_1
    requests = [d.tick(gear=0)[0].gear_request for _ in range(5)]
    assert requests == [GearRequest.UPSHIFT_1] * 4 + [GearRequest.HOLD]
    assert d.state.stats.shift_ack_timeouts == 1


# --- plausibility ranges -----------------------------------------------------------------------

_TOP_SHAFT = LIMITS.engine_speed_plausible_max_rpm / LIMITS.gear_ratios[-1]
PLAUSIBLE_RANGES = {
    "driver_demand_pct": TORQUE_RANGE_PCT,
    "actual_torque_pct": TORQUE_RANGE_PCT,
    "accel_pedal_pct": (0.0, 100.0),
    "brake_pedal_pct": (0.0, 100.0),
    "max_available_pct": (0.0, 100.0),
    "engine_speed_rpm": (0.0, LIMITS.engine_speed_plausible_max_rpm),
    "vehicle_speed_kph": (0.0, LIMITS.vehicle_speed_plausible_max_kph),
    "output_shaft_speed_rpm": (0.0, _TOP_SHAFT),
}


@pytest.mark.parametrize("name", sorted(PLAUSIBLE_RANGES))
def test_plausible_ranges_include_both_ends_and_nothing_beyond(name):
    spec = SIGNALS[SIGNAL_INDEX[name]]
    lo, hi = PLAUSIBLE_RANGES[name]
    for limit, outward in ((lo, -math.inf), (hi, math.inf)):
        assert plausible(spec, limit, LIMITS), (name, limit)
        assert plausible(spec, math.nextafter(limit, -outward), LIMITS)  # one step inside
        assert not plausible(spec, math.nextafter(limit, outward), LIMITS)  # one step out


def test_plausible_gears_are_whole_numbers_from_the_lowest_reverse_to_the_top_gear():
    spec = SIGNALS[SIGNAL_INDEX["current_gear"]]
    lo, hi = LIMITS.gear_plausible_min, LIMITS.n_gears
    for g in (lo, 0, 1, hi):
        assert plausible(spec, float(g), LIMITS), g
    for g in (lo - 1, hi + 1, 2.5):
        assert not plausible(spec, float(g), LIMITS), g


# --- freshness, speed cross-check, sample times ---------------------------------------------------


def test_a_reading_of_age_zero_is_fresh_and_a_negative_age_is_not():
    d = Drive()
    d.engage()
    d.tick(engine_speed_rpm=Reading(1868.0, 0.0))
    assert d.mode is Mode.ACTIVE
    d.tick(engine_speed_rpm=Reading(1868.0, math.nextafter(0.0, -1.0)))
    assert d.mode is Mode.FALLBACK


def test_speed_mismatch_hands_back_only_beyond_exactly_the_limit():
    # 7.2 km/h against a standing output shaft is exactly 2.0 m/s apart (7.2 = 2 x 3.6 in binary)
    assert LIMITS.speed_mismatch_max_mps == 7.2 / 3.6
    slow = {"vehicle_speed_kph": 7.2, "output_shaft_speed_rpm": 0.0, "current_gear": 1.0}
    d = Drive(limits=Limits(active_speed_min_kph=0.0), **slow)
    d.engage()  # entry allowed at exactly the limit
    d.tick(vehicle_speed_kph=math.nextafter(7.2, 0.0))  # one step inside
    assert d.mode is Mode.ACTIVE
    _, reason = d.tick(vehicle_speed_kph=math.nextafter(7.2, 10.0))  # one step outside
    assert d.mode is Mode.FALLBACK and "differ by" in reason


def test_the_speed_plausibility_gap_is_between_sample_times_not_call_times():
    # the last good CCVS1 sample was 0.2 s old; 0.1 s later a brand-new one is 6 km/h faster:
    # 0.3 s between the samples allows 9 km/h, so it is believed (not held)
    d = Drive(dt=0.1)
    d.engage()
    d.tick(vehicle_speed_kph=Reading(60.0, 0.2))
    held = d.state.stats.held_samples
    d.tick(vehicle_speed_kph=Reading(66.0, 0.0), output_shaft_speed_rpm=shaft_rpm_at(66.0))
    assert d.state.stats.held_samples == held
    assert d.mode is Mode.ACTIVE


def test_a_speed_jump_of_exactly_the_plausible_rate_is_believed():
    # 0.125 s between samples (exact): 30 km/h/s allows exactly 3.75 km/h
    d = Drive(dt=0.125)
    d.engage()
    d.tick(vehicle_speed_kph=Reading(60.0, 0.0))
    held = d.state.stats.held_samples
    at = {"vehicle_speed_kph": Reading(63.75, 0.0), "output_shaft_speed_rpm": shaft_rpm_at(63.75)}
    d.tick(**at)
    assert d.state.stats.held_samples == held  # believed
    beyond = math.nextafter(63.75 + 3.75, math.inf)
    d.tick(vehicle_speed_kph=Reading(beyond, 0.0), output_shaft_speed_rpm=shaft_rpm_at(beyond))
    assert d.state.stats.held_samples == held + 1  # one step more: held, not believed


# CCVS1 at 125 ms: the hold window is 1.5 periods = 0.1875 s, exact in binary
_HOLD = Limits(ccvs1_period_s=0.125)
_BAD = SignalStatus.ERROR


@pytest.mark.parametrize(("gap_s", "held"), [(0.125, True), (0.1875, True), (0.25, False)])
def test_a_bad_sample_is_bridged_up_to_exactly_the_hold_window_after_the_last_good(gap_s, held):
    d = Drive(limits=_HOLD, dt=0.0625)
    d.engage()
    d.tick(vehicle_speed_kph=Reading(60.0, 0.0))
    d.tick(dt=gap_s, vehicle_speed_kph=Reading(math.nan, 0.0, _BAD))
    assert (d.mode is Mode.ACTIVE) is held


@pytest.mark.parametrize(("age_s", "held"), [(0.125, True), (0.1875, True), (0.25, False)])
def test_a_bad_sample_is_bridged_only_while_it_is_at_most_the_hold_window_old(age_s, held):
    # the bad sample is the frame right after the last good one (same sample time)
    d = Drive(limits=_HOLD, dt=0.0625)
    d.engage()
    d.tick(vehicle_speed_kph=Reading(60.0, 0.0))
    d.tick(dt=age_s, vehicle_speed_kph=Reading(math.nan, age_s, _BAD))
    assert (d.mode is Mode.ACTIVE) is held


def test_a_soft_handback_completes_only_once_the_offset_is_within_eps_of_the_driver():
    # offset 2e-9 %-pt ramped back at exactly 1e-9 per call (a 2^-30 s step and a rate of
    # 1e-9 x 2^30 %/s: all exact): 1e-9 away is not yet "at the driver", 0 is
    step_s = 2.0**-30
    lim = Limits(rate_toward_pct_per_s=1e-9 / step_s)
    d = Drive(limits=lim, dt=0.125, driver_demand_pct=0.0)
    d.engage()
    d.run(0.25, torque=2e-9)
    assert d.state.torque_offset_pct == 2e-9
    t, state = d.t, d.state
    modes = []
    for _ in range(2):
        t += step_s
        inp = make_inputs(t, driver_demand_pct=0.0, eco_enable=False)
        state, _, _ = step(state, inp, PolicyProposal(2e-9, 0.0, 0, 99_999, t), lim)
        modes.append(state.mode)
    assert modes == [Mode.ACTIVE, Mode.PASSIVE]
