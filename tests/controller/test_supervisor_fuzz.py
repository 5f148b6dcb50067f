"""Property tests: whatever the policy emits and whatever the bus delivers, every command the
supervisor returns is inside the envelope, rate limits hold, and stale inputs hand back in the
same call.
"""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.supervisor import (
    TORQUE_RESOLUTION_PCT,
    XBR_RESOLUTION_MPS2,
    FrameHealth,
    GearRequest,
    Limits,
    Mode,
    OverrideMode,
    Pgn,
    PolicyProposal,
    Reading,
    SignalStatus,
    SupervisorInputs,
    envelope_violations,
    initial_state,
    step,
)

LIMITS = Limits()
SETTINGS = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _shaft_rpm(speed_kph: float) -> float:
    return speed_kph / 3.6 / (2 * math.pi * LIMITS.wheel_radius_m) * 60.0 * LIMITS.final_drive_ratio


HEALTHY = {
    "driver_demand_pct": 50.0,
    "actual_torque_pct": 48.0,
    "engine_speed_rpm": 1868.0,
    "vehicle_speed_kph": 60.0,
    "accel_pedal_pct": 0.0,
    "brake_pedal_pct": 0.0,
    "brake_switch": 0.0,
    "current_gear": 8.0,
    "shift_in_process": 0.0,
    "output_shaft_speed_rpm": _shaft_rpm(60.0),
    "max_available_pct": 90.0,
}
PGN_OF = {
    "driver_demand_pct": Pgn.EEC1,
    "actual_torque_pct": Pgn.EEC1,
    "engine_speed_rpm": Pgn.EEC1,
    "vehicle_speed_kph": Pgn.CCVS1,
    "accel_pedal_pct": Pgn.EEC2,
    "brake_pedal_pct": Pgn.EBC1,
    "brake_switch": Pgn.CCVS1,
    "current_gear": Pgn.ETC2,
    "shift_in_process": Pgn.ETC1,
    "output_shaft_speed_rpm": Pgn.ETC1,
}


def inputs_at(now_s: float, readings: dict | None = None, **flags) -> SupervisorInputs:
    values = {k: Reading(v, 0.002) for k, v in HEALTHY.items()}
    values.update(readings or {})
    flags.setdefault("eco_enable", True)
    flags.setdefault("model_verified", True)
    return SupervisorInputs(now_s=now_s, **values, **flags)


def _engaged():
    state, t = initial_state(), 0.0
    for i in range(120):
        t = round(t + 0.01, 9)
        inp = inputs_at(t, eco_enable=i >= 110)
        state, _, _ = step(state, inp, PolicyProposal(50.0, 0.0, 0, i, t), LIMITS)
    assert state.mode is Mode.ACTIVE
    return state, t


ENGAGED, T_ENGAGED = _engaged()

WILD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(
        [
            math.nan,
            math.inf,
            -math.inf,
            1e308,
            -1e308,
            5e-324,
            -5e-324,
            0.0,
            -0.0,
            125.0,
            125.0001,
            -125.0,
            -15.687,
            -15.6871,
            1e-12,
        ]
    ),
    st.floats(-130.0, 130.0),
)
TORQUES = st.one_of(WILD, st.floats(0.0, 100.0))
BRAKES = st.one_of(WILD, st.floats(-3.0, 0.0))
GEARS = st.one_of(st.sampled_from([-1, 0, 1, 2, -2, 0.5, math.nan, math.inf]), WILD)
DTS = st.sampled_from([0.0, 0.001, 0.01, 0.013, 0.02, 0.05, 0.1, 0.37])


def check(cmd, state, inp):
    problems = envelope_violations(cmd, inp, LIMITS)
    assert not problems, (cmd, problems)
    assert cmd.mode is state.mode
    if state.mode is not Mode.ACTIVE:
        assert cmd.is_handback
    if cmd.engine_torque_pct is not None:
        t = cmd.engine_torque_pct
        assert LIMITS.torque_min_pct <= t <= LIMITS.torque_max_pct
        assert abs(t / TORQUE_RESOLUTION_PCT - round(t / TORQUE_RESOLUTION_PCT)) < 1e-9
    if cmd.brake_accel_mps2 is not None:
        b = cmd.brake_accel_mps2
        assert LIMITS.brake_min_accel_mps2 <= b < 0
        assert abs(b / XBR_RESOLUTION_MPS2 - round(b / XBR_RESOLUTION_MPS2)) < 1e-6
    assert isinstance(cmd.gear_request, GearRequest)


@SETTINGS
@given(
    st.lists(
        st.tuples(
            DTS,
            TORQUES,
            BRAKES,
            GEARS,
            st.integers(0, 100),  # driver's demand, SPN 512 is 1 %/bit
            st.sampled_from([0.0, 0.4, 30.0]),  # accelerator pedal
            st.booleans(),  # new proposal (else the same seq is seen again)
        ),
        min_size=1,
        max_size=30,
    )
)
def test_whatever_the_policy_emits_the_command_stays_in_the_envelope(steps):
    state, t = ENGAGED, T_ENGAGED
    seq = 10_000
    prev_cmd = prev_driver = None
    for dt, torque, brake, gear, driver, pedal, new in steps:
        t = round(t + dt, 9)
        seq += int(new)
        readings = {
            "driver_demand_pct": Reading(float(driver), 0.002),
            "accel_pedal_pct": Reading(pedal, 0.002),
            "max_available_pct": None,
        }
        inp = inputs_at(t, readings)
        proposal = PolicyProposal(torque, brake, gear, seq, t)
        state, cmd, _ = step(state, inp, proposal, LIMITS)
        check(cmd, state, inp)
        if cmd.mode is Mode.ACTIVE:
            assert cmd.override_mode is OverrideMode.TORQUE_CONTROL
            lo = max(LIMITS.torque_min_pct, driver - LIMITS.authority_down_pct)
            hi = min(LIMITS.torque_max_pct, driver + LIMITS.authority_up_pct)
            assert lo <= cmd.engine_torque_pct <= hi
            if (
                prev_cmd is not None
                and prev_cmd.mode is Mode.ACTIVE
                and prev_driver is not None
                and dt > 0
            ):
                # growth of |request - driver| per call is rate-limited (plus one grid step)
                grow = abs(cmd.engine_torque_pct - driver) - abs(
                    prev_cmd.engine_torque_pct - prev_driver
                )
                allowed = LIMITS.rate_away_pct_per_s * min(dt, LIMITS.control_period_s)
                assert grow <= allowed + TORQUE_RESOLUTION_PCT + 1e-9, (grow, allowed)
        prev_cmd, prev_driver = cmd, float(driver)


READING_VALUES = st.one_of(WILD, st.sampled_from([0.0, 1.0, 8.0, 60.0, 1868.0]))
AGES = st.one_of(
    st.just(0.002),
    st.floats(0.0, 1.0),
    st.sampled_from([math.nan, math.inf, -0.001, 0.03, 0.0301, 0.06, 0.3]),
)
STATUSES = st.sampled_from(list(SignalStatus))


@st.composite
def perturbed_inputs(draw, now_s: float, counts: dict):
    readings = {}
    for name in HEALTHY:
        if draw(st.integers(0, 9)) == 0:
            if name == "max_available_pct" and draw(st.booleans()):
                readings[name] = None
            else:
                readings[name] = Reading(draw(READING_VALUES), draw(AGES), draw(STATUSES))
    flags = {
        "eco_enable": draw(st.booleans()),
        "model_verified": draw(st.integers(0, 19)) != 0,
        "send_failed": draw(st.integers(0, 9)) == 0,
        "bus_lost": draw(st.integers(0, 49)) == 0,
        "foreign_sa_frame": draw(st.integers(0, 49)) == 0,
        "loop_overrun": draw(st.integers(0, 19)) == 0,
        "release_requested": draw(st.integers(0, 19)) == 0,
    }
    health = {}
    for pgn in draw(st.lists(st.sampled_from(list(Pgn)), max_size=3)):
        old = counts.get(pgn, FrameHealth())
        inc = draw(st.tuples(*[st.integers(0, 3)] * 4))
        counts[pgn] = FrameHealth(
            *(
                a + b
                for a, b in zip(
                    (
                        old.good_frames,
                        old.wrong_dlc_frames,
                        old.bad_counter_frames,
                        old.bad_checksum_frames,
                    ),
                    inc,
                )
            )
        )
        health[pgn] = counts[pgn]
    return inputs_at(now_s, readings, frame_health=health, **flags)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data(), st.booleans())
def test_whatever_the_bus_delivers_the_supervisor_never_raises_and_stays_in_envelope(
    data, start_engaged
):
    state, t = (ENGAGED, T_ENGAGED) if start_engaged else (initial_state(), 0.0)
    counts: dict = {}
    for i in range(data.draw(st.integers(1, 25))):
        t = round(t + data.draw(DTS), 9)
        inp = data.draw(perturbed_inputs(t, counts))
        if data.draw(st.integers(0, 9)) == 0:
            proposal = None
        else:
            proposal = PolicyProposal(
                data.draw(TORQUES),
                data.draw(BRAKES),
                data.draw(GEARS),
                i,
                t - data.draw(st.sampled_from([0.0, 0.05, 0.2, 0.21, -0.01, math.nan])),
            )
        before = state
        state, cmd, reason = step(state, inp, proposal, LIMITS)
        check(cmd, state, inp)
        assert isinstance(reason, str) and reason
        if before.mode is Mode.FAULT:
            assert state.mode is Mode.FAULT  # latched
        if before.mode is not Mode.ACTIVE and state.mode is Mode.ACTIVE:
            assert inp.eco_enable and not before.enable_prev  # only on a rising edge


@SETTINGS
@given(
    st.sampled_from(sorted(PGN_OF)),
    st.floats(1.000001, 1000.0),
    DTS,
    st.sampled_from(list(SignalStatus)),
)
def test_stale_input_hands_back_within_one_call(signal, factor, dt, status):
    t = round(T_ENGAGED + dt, 9)
    age = factor * LIMITS.stale_after_s(PGN_OF[signal])
    inp = inputs_at(t, {signal: Reading(HEALTHY[signal], age, status)})
    state, cmd, _ = step(ENGAGED, inp, PolicyProposal(60.0, -1.0, 1, 99_999, t), LIMITS)
    assert cmd.is_handback
    assert state.mode is Mode.FALLBACK
