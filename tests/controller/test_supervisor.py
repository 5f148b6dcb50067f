"""Safety supervisor: one test per row of safety_anchors.md part B, the mode x conditions
product, and opendbc-style boundary sweeps around every limit.

Every call goes through the real ``step`` in time order, the way the loop drives it, and every
command it returns is also checked with ``command_in_envelope`` (see ``Drive.tick``).
"""

from __future__ import annotations

import itertools
import math

import pytest

from controller.supervisor import (
    TORQUE_RESOLUTION_PCT,
    Cause,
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
    command_in_envelope,
    envelope_violations,
    handback_command,
    initial_state,
    predicted_engine_speed_rpm,
    shift_block_reason,
    step,
    torque_nm_to_pct,
)

LIMITS = Limits()
AGE_S = 0.002  # every reading is 2 ms old unless a test says otherwise


def shaft_rpm_at(speed_kph: float, limits: Limits = LIMITS) -> float:
    """Output shaft speed for a wheel-based speed (independent of the supervisor's formula)."""
    wheel_rpm = speed_kph / 3.6 / (2 * math.pi * limits.wheel_radius_m) * 60.0
    return wheel_rpm * limits.final_drive_ratio


#: 60 km/h in 8th gear: 1384 rpm at the output shaft, 1868 rpm at the engine. 9th gives 1384 rpm,
#: 7th 2519 rpm (above max - margin = 2300): an upshift is allowed, a downshift is not.
NOMINAL = {
    "driver_demand_pct": 50.0,
    "actual_torque_pct": 48.0,
    "engine_speed_rpm": 1868.0,
    "vehicle_speed_kph": 60.0,
    "accel_pedal_pct": 40.0,
    "brake_pedal_pct": 0.0,
    "brake_switch": 0.0,
    "current_gear": 8.0,
    "shift_in_process": 0.0,
    "output_shaft_speed_rpm": shaft_rpm_at(60.0),
    "max_available_pct": None,
    "clutch_switch": 0.0,
    "kickdown_switch": 0.0,
    "abs_asr_active": 0.0,
}
SIGNAL_PGN = {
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
    "clutch_switch": Pgn.CCVS1,
    "kickdown_switch": Pgn.EEC2,
    "abs_asr_active": Pgn.EBC1,
}
CRITICAL_SIGNALS = tuple(SIGNAL_PGN)
FLAG_NAMES = (
    "eco_enable",
    "model_verified",
    "send_failed",
    "bus_lost",
    "foreign_sa_frame",
    "loop_overrun",
    "release_requested",
    "frame_health",
)


def make_inputs(now_s: float, **over) -> SupervisorInputs:
    """Nominal healthy inputs at ``now_s``; a keyword replaces a value (float), a whole
    ``Reading``, or a flag."""
    flags = {k: over.pop(k) for k in list(over) if k in FLAG_NAMES}
    values = {**NOMINAL, **over}
    readings = {}
    for name, v in values.items():
        if v is None or isinstance(v, Reading):
            readings[name] = v
        else:
            readings[name] = Reading(float(v), AGE_S)
    flags.setdefault("eco_enable", False)
    flags.setdefault("model_verified", True)
    return SupervisorInputs(now_s=now_s, **readings, **flags)


class Drive:
    """Runs the real supervisor through time like the control loop does."""

    def __init__(self, limits: Limits = LIMITS, dt: float = 0.01, **defaults):
        self.limits = limits
        self.dt = dt
        self.defaults = defaults
        self.state = initial_state()
        self.t = 0.0
        self.seq = 0
        self.enable = False
        self.inputs: SupervisorInputs | None = None

    def tick(
        self,
        dt: float | None = None,
        *,
        torque: object = "driver",
        brake: float = 0.0,
        gear: float = 0,
        proposal: object = "auto",
        new_seq: bool = True,
        **over,
    ):
        self.t = round(self.t + (self.dt if dt is None else dt), 9)
        kw = {"eco_enable": self.enable, **self.defaults, **over}
        inp = make_inputs(self.t, **kw)
        if proposal == "auto":
            if new_seq:
                self.seq += 1
            driver = inp.driver_demand_pct.value
            proposal = PolicyProposal(
                driver if torque == "driver" else torque, brake, gear, self.seq, self.t
            )
        self.state, cmd, reason = step(self.state, inp, proposal, self.limits)
        self.inputs = inp
        assert command_in_envelope(cmd, inp, self.limits), envelope_violations(
            cmd, inp, self.limits
        )
        assert cmd.mode is self.state.mode
        return cmd, reason

    def run(self, seconds: float, **kw):
        out = None
        for _ in range(round(seconds / self.dt)):
            out = self.tick(**kw)
        return out

    def engage(self, **kw):
        """Healthy for entry_hold_s with the switch off, then a rising edge."""
        self.enable = False
        self.run(self.limits.entry_hold_s + self.dt, **kw)
        self.enable = True
        cmd, reason = self.tick(**kw)
        assert self.state.mode is Mode.ACTIVE, reason
        return cmd

    @property
    def mode(self) -> Mode:
        return self.state.mode


def torque_of(cmd) -> float:
    assert cmd.override_mode is OverrideMode.TORQUE_CONTROL, cmd
    return cmd.engine_torque_pct


def assert_handback(cmd):
    assert cmd.is_handback, cmd
    assert cmd.override_mode is OverrideMode.DISABLED
    assert cmd.engine_torque_pct is None
    assert cmd.brake_accel_mps2 is None
    assert cmd.gear_request is GearRequest.TAKE_NO_ACTION


def engaged_with_offset(offset_pct: float = 10.0, **kw) -> Drive:
    """ACTIVE with the torque request ``offset_pct`` above the driver's demand."""
    d = Drive(**kw)
    d.engage()
    d.run(abs(offset_pct) / d.limits.rate_away_pct_per_s + 0.05, torque=50.0 + offset_pct)
    return d


# ============================================================================================
# Part B row 1 - stale inputs
# ============================================================================================


@pytest.mark.parametrize("signal", CRITICAL_SIGNALS)
def test_row1_stale_input_hands_back_in_the_same_call(signal):
    d = engaged_with_offset(10.0)
    pgn = SIGNAL_PGN[signal]
    value = NOMINAL[signal]
    cmd, reason = d.tick(torque=60.0, **{signal: Reading(value, LIMITS.stale_after_s(pgn) + 1e-4)})
    assert_handback(cmd)
    assert d.mode is Mode.FALLBACK
    assert cmd.causes & Cause.STALE_INPUT
    assert pgn.name in reason and signal in reason


@pytest.mark.parametrize("pgn", sorted({SIGNAL_PGN[s] for s in CRITICAL_SIGNALS}))
def test_row1_stale_boundary_is_three_periods(pgn):
    signal = next(s for s in CRITICAL_SIGNALS if SIGNAL_PGN[s] is pgn)
    limit = (
        3
        * {
            Pgn.EEC1: 0.020,
            Pgn.EEC2: 0.050,
            Pgn.ETC1: 0.010,
            Pgn.ETC2: 0.100,
            Pgn.CCVS1: 0.100,
            Pgn.EBC1: 0.100,
        }[pgn]
    )
    assert LIMITS.stale_after_s(pgn) == pytest.approx(limit)
    d = Drive()
    d.engage()
    for age in (limit - 1e-3, limit - 1e-6, LIMITS.stale_after_s(pgn)):
        d.tick(**{signal: Reading(NOMINAL[signal], age)})
        assert d.mode is Mode.ACTIVE, age
    d.tick(**{signal: Reading(NOMINAL[signal], LIMITS.stale_after_s(pgn) + 1e-6)})
    assert d.mode is Mode.FALLBACK


def test_row1_stale_handback_at_the_policy_period():
    d = Drive(dt=0.1)
    d.engage()
    cmd, _ = d.tick(torque=55.0)
    assert cmd.override_mode is OverrideMode.TORQUE_CONTROL
    cmd, _ = d.tick(torque=55.0, engine_speed_rpm=Reading(1868.0, 0.0601))
    assert_handback(cmd)


def test_row1_never_received_input_blocks_entry():
    d = Drive(output_shaft_speed_rpm=Reading(math.nan, math.inf, SignalStatus.NOT_AVAILABLE))
    d.run(1.5)
    d.enable = True
    cmd, reason = d.tick()
    assert d.mode is Mode.PASSIVE
    assert_handback(cmd)
    assert "output_shaft_speed_rpm" in reason


@pytest.mark.parametrize("bad_age", [math.nan, -0.001, math.inf, "0.01"])
def test_row1_meaningless_age_counts_as_stale(bad_age):
    d = Drive()
    d.engage()
    cmd, _ = d.tick(driver_demand_pct=Reading(50.0, bad_age))
    assert_handback(cmd)
    assert cmd.causes & Cause.STALE_INPUT


def test_row1_noncritical_max_available_stale_is_ignored():
    d = Drive(max_available_pct=Reading(55.0, 0.002))
    d.engage()
    cmd = d.run(0.6, torque=70.0)[0]
    assert torque_of(cmd) == 55.0  # the bound applies while valid
    cmd = d.run(0.3, torque=70.0, max_available_pct=Reading(55.0, 10.0))[0]
    assert d.mode is Mode.ACTIVE
    assert torque_of(cmd) == 70.0  # stale: the bound is dropped, the authority band remains


def test_row1_reentry_needs_a_healthy_period_and_a_new_edge():
    d = Drive()
    d.engage()
    d.tick(engine_speed_rpm=Reading(1868.0, 1.0))
    assert d.mode is Mode.FALLBACK
    # the switch stays on: never back to ACTIVE by itself
    for _ in range(300):
        d.tick()
        assert d.mode is not Mode.ACTIVE
    # healthy for 3 s by now, but an edge needs the switch released first
    d.enable = False
    d.tick()
    d.enable = True
    d.tick()
    assert d.mode is Mode.ACTIVE
    # now a second fault, and an edge only 0.5 s after it cleared: refused
    d.tick(loop_overrun=True)
    assert d.mode is Mode.FALLBACK
    d.enable = False
    d.run(0.5)
    d.enable = True
    cmd, reason = d.tick()
    assert d.mode is Mode.PASSIVE and "ignored" in reason
    assert_handback(cmd)
    # holding the switch does not help; a new edge after >= 1 s does
    d.run(0.6)
    assert d.mode is Mode.PASSIVE
    d.enable = False
    d.tick()
    d.enable = True
    d.tick()
    assert d.mode is Mode.ACTIVE


def test_row1_entry_needs_one_second_of_health_before_the_edge():
    d = Drive()
    d.run(LIMITS.entry_hold_s - 0.02)
    d.enable = True
    _, reason = d.tick()
    assert d.mode is Mode.PASSIVE and "ignored" in reason
    d = Drive()
    d.run(LIMITS.entry_hold_s)
    d.enable = True
    d.tick()
    assert d.mode is Mode.ACTIVE


# ============================================================================================
# Part B row 2 - not available, error, implausible values
# ============================================================================================


@pytest.mark.parametrize(
    "status", [SignalStatus.NOT_AVAILABLE, SignalStatus.ERROR, SignalStatus.IMPLAUSIBLE]
)
@pytest.mark.parametrize("signal", CRITICAL_SIGNALS)
def test_row2_one_invalid_sample_is_held_two_hand_back(signal, status):
    period = LIMITS.period_s(SIGNAL_PGN[signal])
    d = Drive()
    d.engage()
    d.tick(dt=period)
    bad = Reading(math.nan, AGE_S, status)
    cmd, reason = d.tick(dt=period, **{signal: bad})
    assert d.mode is Mode.ACTIVE, reason
    assert d.state.stats.held_samples >= 1
    d.tick(dt=period)  # a good sample again: fine
    d.tick(dt=period, **{signal: bad})
    assert d.mode is Mode.ACTIVE
    cmd, reason = d.tick(dt=period, **{signal: bad})  # second in a row
    assert_handback(cmd)
    assert cmd.causes & Cause.INVALID_INPUT
    assert signal in reason


def test_row2_held_value_is_the_last_good_one():
    d = Drive(max_available_pct=Reading(100.0, AGE_S))
    d.engage()
    d.run(0.5, torque=80.0, driver_demand_pct=60.0)
    cmd, _ = d.tick(torque=80.0, driver_demand_pct=60.0)
    assert torque_of(cmd) == 80.0  # band around 60: up to 80
    # one EEC1 sample with the driver's demand not available: band around the held 60
    cmd, _ = d.tick(torque=95.0, driver_demand_pct=Reading(math.nan, AGE_S, SignalStatus.ERROR))
    assert torque_of(cmd) == 80.0


def test_row2_invalid_sample_not_held_beyond_its_own_period():
    d = Drive()
    d.engage()
    # the same bad ETC1 sample seen again 20 ms later (no newer frame): no longer bridged
    d.tick(shift_in_process=Reading(math.nan, 0.002, SignalStatus.NOT_AVAILABLE))
    assert d.mode is Mode.ACTIVE
    cmd, _ = d.tick(shift_in_process=Reading(math.nan, 0.016, SignalStatus.NOT_AVAILABLE))
    assert_handback(cmd)


@pytest.mark.parametrize(
    ("signal", "value"),
    [
        ("driver_demand_pct", 126.0),
        ("driver_demand_pct", math.nan),
        ("actual_torque_pct", -126.0),
        ("engine_speed_rpm", 3000.5),
        ("engine_speed_rpm", -1.0),
        ("vehicle_speed_kph", 150.5),
        ("accel_pedal_pct", 100.4),
        ("brake_pedal_pct", -0.4),
        ("brake_switch", 0.5),
        ("current_gear", 11.0),
        ("current_gear", 7.5),
        ("current_gear", -3.0),
        ("shift_in_process", 2.0),
        ("output_shaft_speed_rpm", 3000.0 / 0.74 + 1.0),
        ("output_shaft_speed_rpm", math.inf),
    ],
)
def test_row2_valid_but_out_of_range_is_implausible(signal, value):
    period = LIMITS.period_s(SIGNAL_PGN[signal])
    d = Drive()
    d.engage()
    d.tick(dt=period, torque=50.0, **{signal: value})
    assert d.mode is Mode.ACTIVE  # first sample bridged
    assert d.state.stats.held_samples == 1
    cmd, _ = d.tick(dt=period, torque=50.0, **{signal: value})
    assert_handback(cmd)


def test_row2_vehicle_speed_jump_is_implausible():
    d = Drive()
    d.engage()
    # 30 km/h per s allowed: 0.30 km/h within one 100 ms CCVS1 period (10 ms ticks here)
    d.tick(dt=0.1, vehicle_speed_kph=60.0, output_shaft_speed_rpm=shaft_rpm_at(60.0))
    d.tick(dt=0.1, vehicle_speed_kph=62.9, output_shaft_speed_rpm=shaft_rpm_at(62.9))
    assert d.state.stats.held_samples == 0
    d.tick(dt=0.1, vehicle_speed_kph=66.1, output_shaft_speed_rpm=shaft_rpm_at(66.1))
    assert d.state.stats.held_samples == 1  # 3.2 km/h in 100 ms: held, not believed
    cmd, _ = d.tick(dt=0.1, vehicle_speed_kph=69.3, output_shaft_speed_rpm=shaft_rpm_at(69.3))
    assert_handback(cmd)


@pytest.mark.parametrize("delta_mps", [1.9, 1.999, -1.999, 2.001, -2.001, 2.1])
def test_row2_wheel_vs_output_shaft_speed_mismatch(delta_mps):
    d = Drive()
    d.engage()
    wrong_shaft = shaft_rpm_at(60.0 + delta_mps * 3.6)
    cmd, _ = d.tick(output_shaft_speed_rpm=wrong_shaft)
    if abs(delta_mps) > LIMITS.speed_mismatch_max_mps + 1e-6:
        assert_handback(cmd)
        assert cmd.causes & Cause.SPEED_MISMATCH
    else:
        assert d.mode is Mode.ACTIVE


def test_row2_codec_status_enum_is_not_mistaken_for_valid():
    from controller import j1939

    d = Drive()
    d.engage()
    d.tick(dt=0.02, engine_speed_rpm=Reading(1868.0, AGE_S, j1939.Status.VALID))
    cmd, _ = d.tick(dt=0.02, engine_speed_rpm=Reading(1868.0, AGE_S, j1939.Status.VALID))
    assert_handback(cmd)  # only SignalStatus.VALID is valid: fail safe


# ============================================================================================
# Part B row 3 - wrong DLC
# ============================================================================================


def test_row3_three_consecutive_wrong_dlc_frames_hand_back():
    d = Drive()
    d.engage(frame_health={Pgn.ETC1: FrameHealth(good_frames=100)})
    for n in (1, 2):
        d.tick(frame_health={Pgn.ETC1: FrameHealth(good_frames=100, wrong_dlc_frames=n)})
        assert d.mode is Mode.ACTIVE
    cmd, reason = d.tick(frame_health={Pgn.ETC1: FrameHealth(good_frames=100, wrong_dlc_frames=3)})
    assert_handback(cmd)
    assert cmd.causes & Cause.FRAME_INTEGRITY
    assert "ETC1" in reason and "wrong length" in reason


def test_row3_a_good_frame_resets_the_wrong_dlc_run():
    d = Drive()
    d.engage(frame_health={Pgn.EEC1: FrameHealth(good_frames=10)})
    seq = [(10, 1), (10, 2), (11, 2), (11, 3), (11, 4), (12, 4)]
    for good, bad in seq:
        d.tick(frame_health={Pgn.EEC1: FrameHealth(good_frames=good, wrong_dlc_frames=bad)})
        assert d.mode is Mode.ACTIVE


def test_row3_wrong_dlc_on_a_noncritical_pgn_does_not_hand_back():
    d = Drive()
    d.engage()
    d.tick(frame_health={Pgn.LFE1: FrameHealth(wrong_dlc_frames=50)})
    assert d.mode is Mode.ACTIVE
    assert d.state.dlc_consecutive[list(Pgn).index(Pgn.LFE1)] == 50  # still counted


def test_row3_frame_health_keyed_by_plain_pgn_number():
    d = Drive()
    d.engage(frame_health={61442: FrameHealth(good_frames=5)})
    cmd, _ = d.tick(frame_health={61442: FrameHealth(good_frames=5, wrong_dlc_frames=3)})
    assert_handback(cmd)


# ============================================================================================
# Part B row 4 - counter and checksum failures (panda strikes)
# ============================================================================================


@pytest.mark.parametrize("kind", ["bad_counter_frames", "bad_checksum_frames"])
def test_row4_fifth_strike_hands_back(kind):
    d = Drive()
    d.engage(frame_health={Pgn.EEC1: FrameHealth(good_frames=100)})
    for n in range(1, 5):
        d.tick(frame_health={Pgn.EEC1: FrameHealth(good_frames=100, **{kind: n})})
        assert d.mode is Mode.ACTIVE
    cmd, reason = d.tick(frame_health={Pgn.EEC1: FrameHealth(good_frames=100, **{kind: 5})})
    assert_handback(cmd)
    assert "strikes" in reason


def test_row4_plus_one_minus_one_clamped():
    d = Drive()
    d.engage(frame_health={Pgn.EEC1: FrameHealth()})
    good = bad = 0
    for _ in range(40):  # bad, good, bad, good...: never more than 1 strike
        bad += 1
        d.tick(frame_health={Pgn.EEC1: FrameHealth(good, 0, bad, 0)})
        good += 1
        d.tick(frame_health={Pgn.EEC1: FrameHealth(good, 0, bad, 0)})
        assert d.mode is Mode.ACTIVE
    # many good frames cannot bank credit below 0: 5 bad in a row still hand back
    good += 1000
    d.tick(frame_health={Pgn.EEC1: FrameHealth(good, 0, bad, 0)})
    for _ in range(4):
        bad += 1
        d.tick(frame_health={Pgn.EEC1: FrameHealth(good, 0, bad, 0)})
        assert d.mode is Mode.ACTIVE
    bad += 1
    cmd, _ = d.tick(frame_health={Pgn.EEC1: FrameHealth(good, 0, bad, 0)})
    assert_handback(cmd)


def test_row4_worst_case_order_within_one_call():
    d = Drive()
    d.engage(frame_health={Pgn.ETC2: FrameHealth()})
    cmd, _ = d.tick(frame_health={Pgn.ETC2: FrameHealth(5, 0, 3, 2)})
    assert_handback(cmd)  # 5 bad and 5 good in one call: the bad ones may have come first


def test_row4_recovery_needs_five_good_frames_then_a_healthy_second():
    d = Drive()
    d.engage(frame_health={Pgn.EEC1: FrameHealth()})
    d.tick(frame_health={Pgn.EEC1: FrameHealth(0, 0, 5, 0)})
    assert d.mode is Mode.FALLBACK
    d.enable = False
    for good in range(1, 5):  # 4 good frames, then a long wait: still blocked
        d.tick(frame_health={Pgn.EEC1: FrameHealth(good, 0, 5, 0)})
    _, reason = d.run(1.5, frame_health={Pgn.EEC1: FrameHealth(4, 0, 5, 0)})
    assert "strikes 1" in reason
    d.enable = True
    d.tick(frame_health={Pgn.EEC1: FrameHealth(4, 0, 5, 0)})
    assert d.mode is Mode.PASSIVE
    d.enable = False
    d.tick(frame_health={Pgn.EEC1: FrameHealth(5, 0, 5, 0)})  # 5th good frame: strikes 0
    d.run(LIMITS.entry_hold_s, frame_health={Pgn.EEC1: FrameHealth(5, 0, 5, 0)})
    d.enable = True
    d.tick(frame_health={Pgn.EEC1: FrameHealth(5, 0, 5, 0)})
    assert d.mode is Mode.ACTIVE


# ============================================================================================
# Part B row 5 - send failures and bus loss
# ============================================================================================


def test_row5_single_send_failure_retries_two_hand_back_and_exit():
    d = engaged_with_offset(10.0)
    cmd, _ = d.tick(torque=60.0, send_failed=True)
    assert d.mode is Mode.ACTIVE and not cmd.exit_requested
    d.tick(torque=60.0)
    cmd, _ = d.tick(torque=60.0, send_failed=True)
    assert d.mode is Mode.ACTIVE
    cmd, reason = d.tick(torque=60.0, send_failed=True)
    assert_handback(cmd)
    assert cmd.exit_requested and cmd.causes & Cause.SEND_FAILURE
    assert "failed sends" in reason


def test_row5_bus_loss_hands_back_and_requests_exit_in_the_same_call():
    d = engaged_with_offset(10.0)
    cmd, _ = d.tick(torque=60.0, bus_lost=True)
    assert_handback(cmd)
    assert cmd.exit_requested and cmd.causes & Cause.BUS_LOSS
    # latched: the bus coming back does not cancel the exit, and there is no re-entry
    d.enable = False
    d.run(2.0)
    d.enable = True
    cmd, reason = d.tick()
    assert d.mode is Mode.PASSIVE and cmd.exit_requested
    assert "exiting" in reason


# ============================================================================================
# Part B row 6 - policy output: NaN, inf, out of range -> safe value, repeated -> FAULT
# ============================================================================================

BAD_OUTPUTS = [
    (math.nan, 0.0, 0),
    (math.inf, 0.0, 0),
    (-math.inf, 0.0, 0),
    (1e300, 0.0, 0),
    (125.0001, 0.0, 0),
    (-200.0, 0.0, 0),
    (None, 0.0, 0),
    (55.0, math.nan, 0),
    (55.0, 1e-12, 0),
    (55.0, -16.0, 0),
    (55.0, 0.0, 2),
    (55.0, 0.0, 0.5),
    (55.0, 0.0, math.nan),
    (55.0, 0.0, "up"),
]


@pytest.mark.parametrize(("torque", "brake", "gear"), BAD_OUTPUTS)
def test_row6_invalid_policy_output_gives_the_safe_value_in_the_same_call(torque, brake, gear):
    d = engaged_with_offset(10.0)
    assert torque_of(d.tick(torque=60.0)[0]) == 60.0
    cmd, reason = d.tick(torque=torque, brake=brake, gear=gear)
    assert d.mode is Mode.ACTIVE
    assert torque_of(cmd) == 50.0  # the driver's demand, immediately (not ramped)
    assert cmd.brake_accel_mps2 is None
    assert cmd.gear_request is GearRequest.TAKE_NO_ACTION
    assert cmd.causes & Cause.POLICY_INVALID
    assert "policy output invalid" in reason


def test_row6_three_consecutive_invalid_outputs_latch_fault():
    d = Drive()
    d.engage()
    d.tick(torque=math.nan)
    d.tick(torque=math.nan)
    d.tick(torque=55.0)  # a good one resets the run
    d.tick(torque=math.nan)
    d.tick(torque=math.nan)
    assert d.mode is Mode.ACTIVE
    cmd, reason = d.tick(torque=math.nan)
    assert d.mode is Mode.FAULT
    assert_handback(cmd)
    assert cmd.causes & Cause.POLICY_FAULT and "consecutive" in reason


def test_row6_five_invalid_outputs_within_a_second_latch_fault():
    d = Drive()
    d.engage()
    for i in range(4):
        d.tick(dt=0.1, torque=math.nan)
        d.tick(dt=0.1, torque=55.0)
        assert d.mode is Mode.ACTIVE, i
    d.tick(dt=0.1, torque=math.nan)  # 5th within 0.8 s
    assert d.mode is Mode.FAULT


def test_row6_invalid_outputs_spread_over_more_than_a_second_do_not_fault():
    d = Drive()
    d.engage()
    for _ in range(10):
        d.tick(dt=0.1, torque=math.nan)
        d.tick(dt=0.1, torque=55.0)
        d.tick(dt=0.1, torque=55.0)
        assert d.mode is Mode.ACTIVE
    assert d.state.stats.policy_violations == 10


def test_row6_the_same_bad_proposal_seen_on_every_tick_counts_once():
    d = Drive()
    d.engage()
    for i in range(10):
        cmd, _ = d.tick(torque=math.nan, new_seq=i == 0)
        assert d.mode is Mode.ACTIVE
        assert torque_of(cmd) == 50.0
    assert d.state.stats.policy_violations == 1


def test_row6_torque_nm_conversion_feeds_invalid_when_reference_unknown():
    assert torque_nm_to_pct(600.0, 1200.0) == 50.0
    for ref in (0.0, -1.0, math.nan, math.inf, None):
        assert math.isnan(torque_nm_to_pct(600.0, ref))
    d = engaged_with_offset(10.0)
    cmd, _ = d.tick(torque=torque_nm_to_pct(720.0, math.nan))
    assert torque_of(cmd) == 50.0 and cmd.causes & Cause.POLICY_INVALID


def test_row6_torque_rate_limits_away_and_toward_the_driver():
    d = Drive()
    d.engage()
    prev = 50.0
    for _ in range(10):  # away from the driver: 0.5 %-pt per 10 ms
        t = torque_of(d.tick(torque=80.0)[0])
        assert t == pytest.approx(prev + 0.5)
        prev = t
    for _ in range(2):  # back towards the driver: 2 %-pt per 10 ms
        t = torque_of(d.tick(torque=40.0)[0])
        assert t == pytest.approx(prev - 2.0)
        prev = t
    # crossing the driver's demand stops at it for one step, then ramps away slowly
    assert torque_of(d.tick(torque=40.0)[0]) == 50.0
    assert torque_of(d.tick(torque=40.0)[0]) == 49.5


def test_row6_torque_rate_limits_scale_with_time_and_cap_at_the_control_period():
    d = Drive(dt=0.1)
    d.engage()
    assert torque_of(d.tick(torque=80.0)[0]) == 55.0
    assert torque_of(d.tick(dt=0.05, torque=80.0)[0]) == 57.5
    assert torque_of(d.tick(dt=1.0, torque=80.0)[0]) == 62.5  # a 1 s gap is not 50 %-pt


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_row6_real_time_window_limits_offset_growth_per_250_ms(sign):
    fast = Limits(rate_away_pct_per_s=1000.0)  # make the RT window the binding limit
    d = Drive(limits=fast)
    d.engage()
    t_entry = d.t
    offsets = []
    for _ in range(40):
        cmd, _ = d.tick(torque=50.0 + sign * 20.0)
        offsets.append((d.t - t_entry, sign * (torque_of(cmd) - 50.0)))
    assert offsets[0][1] == 10.0  # per-step limit (1000 %/s x 10 ms)
    for elapsed, off in offsets:
        if elapsed < fast.rt_window_s + 0.01 - 1e-9:
            assert off <= fast.rt_max_delta_pct
    assert max(off for _, off in offsets) == 20.0  # the next window allows the rest


def test_row6_torque_clamp_authority_band_and_absolute_limits():
    d = Drive(max_available_pct=Reading(100.0, AGE_S))
    d.engage()
    assert torque_of(d.run(1.0, torque=125.0)[0]) == 70.0  # driver 50 + 20
    # (crossing the driver's demand waits at it until the real-time window rolls over)
    assert torque_of(d.run(2.0, torque=0.0)[0]) == 10.0  # driver 50 - 40
    assert d.state.stats.torque_clamps > 0
    # the driver's demand moves: the band moves with it
    assert torque_of(d.run(1.0, torque=0.0, driver_demand_pct=20.0)[0]) == 0.0  # torque_min
    assert torque_of(d.run(1.0, torque=125.0, driver_demand_pct=95.0)[0]) == 100.0  # max
    # the engine's actual max available caps the request, in the same call
    cmd, _ = d.tick(torque=125.0, driver_demand_pct=95.0, max_available_pct=60.4)
    assert torque_of(cmd) == 60.375


def test_row6_brake_demand_ramps_is_clamped_and_never_with_added_torque():
    d = Drive(accel_pedal_pct=0.0)
    d.engage()
    cmd, _ = d.tick(brake=-3.0, torque=70.0)
    assert cmd.brake_accel_mps2 == pytest.approx(-0.025, abs=1 / 2048)
    assert torque_of(cmd) <= 50.0  # no added torque while braking
    cmd, _ = d.run(1.0, brake=-3.0, torque=70.0)
    assert cmd.brake_accel_mps2 == LIMITS.brake_min_accel_mps2
    assert torque_of(cmd) == 50.0
    b0 = cmd.brake_accel_mps2
    cmd, _ = d.tick(brake=0.0)
    assert cmd.brake_accel_mps2 == pytest.approx(b0 + 0.05, abs=1 / 2048)
    # accelerator pressed: XBR inactive in the same call
    cmd, _ = d.tick(brake=-3.0, accel_pedal_pct=0.4)
    assert cmd.brake_accel_mps2 is None


def test_row6_shift_request_repeated_until_acknowledged_then_dwell():
    d = Drive()
    d.engage()
    cmd, _ = d.tick(gear=1)
    assert cmd.gear_request is GearRequest.UPSHIFT_1
    cmd, _ = d.tick(gear=0)  # not acknowledged yet: keep asking, whatever the policy says now
    assert cmd.gear_request is GearRequest.UPSHIFT_1
    cmd, _ = d.tick(gear=1, shift_in_process=1.0)
    assert cmd.gear_request is GearRequest.TAKE_NO_ACTION  # let the TCM finish
    s9 = {"current_gear": 9.0, "engine_speed_rpm": 1384.0}
    cmd, _ = d.tick(gear=1, **s9)
    assert cmd.gear_request is GearRequest.HOLD  # 9 -> 10 is feasible but inside the dwell
    assert d.state.stats.shift_requests == 1
    # the dwell runs from the later of our request and the observed gear change
    t_ref = max(d.state.last_shift_request_s, d.state.last_gear_change_s)
    assert t_ref == d.t
    for _ in range(400):
        cmd, reason = d.tick(gear=1, **s9)
        elapsed = d.t - t_ref
        if elapsed < LIMITS.shift_dwell_s - 1e-6:
            assert cmd.gear_request is GearRequest.HOLD, reason
        elif elapsed > LIMITS.shift_dwell_s + 1e-6:
            assert cmd.gear_request is GearRequest.UPSHIFT_1, reason
            break
    assert d.state.stats.shift_requests == 2


def test_row6_gear_change_acknowledges_the_request_no_double_shift():
    # The TCM may finish a shift between two ETC1 samples: the new gear alone is the ack.
    d = Drive()
    d.engage()
    assert d.tick(gear=1)[0].gear_request is GearRequest.UPSHIFT_1
    s9 = {"current_gear": 9.0, "engine_speed_rpm": 1384.0}
    for _ in range(20):  # 9 -> 10 would be feasible, but it would be a second shift
        cmd, _ = d.tick(gear=0, **s9)
        assert cmd.gear_request is GearRequest.HOLD
    assert d.state.pending_shift is None


def test_row6_unacknowledged_shift_request_is_dropped():
    d = Drive()
    d.engage()
    d.tick(gear=1)
    t_req = d.t
    for _ in range(60):
        cmd, _ = d.tick(gear=0)
        elapsed = d.t - t_req
        if elapsed < LIMITS.shift_ack_timeout_s - 1e-6:
            assert cmd.gear_request is GearRequest.UPSHIFT_1
        elif elapsed > LIMITS.shift_ack_timeout_s + 1e-6:
            assert cmd.gear_request is GearRequest.HOLD
    assert d.state.stats.shift_ack_timeouts == 1


@pytest.mark.parametrize(
    ("gear", "u", "blocked_because"),
    [
        (8.0, -1, "would be"),  # 7th: 2519 rpm
        (0.0, 1, "not a forward gear"),
        (-1.0, 1, "not a forward gear"),
        (10.0, 1, "no gear 11"),
        (1.0, -1, "no gear 0"),
    ],
)
def test_row6_shift_interlocks(gear, u, blocked_because):
    d = Drive()
    d.engage(current_gear=gear)
    cmd, reason = d.tick(gear=u, current_gear=gear)
    assert cmd.gear_request is GearRequest.HOLD
    assert blocked_because in reason
    assert d.state.stats.shifts_blocked == 1


def test_row6_no_shift_while_one_is_in_process_or_from_held_data():
    d = Drive()
    d.engage()
    cmd, _ = d.tick(gear=1, shift_in_process=1.0)
    assert cmd.gear_request is GearRequest.TAKE_NO_ACTION
    cmd, _ = d.tick(gear=1, current_gear=Reading(math.nan, AGE_S, SignalStatus.NOT_AVAILABLE))
    assert d.mode is Mode.ACTIVE  # the value is held for one sample ...
    assert cmd.gear_request is GearRequest.TAKE_NO_ACTION  # ... but never shifted on
    cmd, _ = d.tick(gear=1)
    assert cmd.gear_request is GearRequest.UPSHIFT_1


def test_row6_pending_shift_withdrawn_when_it_becomes_infeasible():
    # at 35.1 km/h 9th gear gives 810 rpm (>= idle + margin = 800): the upshift is allowed
    at = {"vehicle_speed_kph": 35.1, "output_shaft_speed_rpm": shaft_rpm_at(35.1)}
    d = Drive(**at, engine_speed_rpm=1093.0)
    d.engage()
    assert d.tick(gear=1)[0].gear_request is GearRequest.UPSHIFT_1
    # the truck slowed before the TCM reacted: 9th would now give 798 rpm
    slow = {"vehicle_speed_kph": 34.6, "output_shaft_speed_rpm": shaft_rpm_at(34.6)}
    cmd, reason = d.tick(gear=0, **slow)
    assert cmd.gear_request is GearRequest.HOLD and "withdrawn" in reason


# ============================================================================================
# Part B row 7 - model file not verified
# ============================================================================================


def test_row7_unverified_model_keeps_the_controller_passive():
    d = Drive(model_verified=False)
    for _ in range(3):
        d.enable = False
        d.run(1.2)
        d.enable = True
        cmd, reason = d.tick()
        assert d.mode is Mode.PASSIVE
        assert_handback(cmd)
        assert "model" in reason


def test_row7_losing_model_verification_latches_fault():
    d = Drive()
    d.engage()
    cmd, reason = d.tick(model_verified=False)
    assert d.mode is Mode.FAULT and "model" in reason
    assert_handback(cmd)
    d.enable = False
    d.run(2.0)
    d.enable = True
    d.tick()
    assert d.mode is Mode.FAULT


# ============================================================================================
# Part B row 8 - overload / loop overrun
# ============================================================================================


def test_row8_loop_overrun_hands_back_and_recovers_like_row1():
    d = engaged_with_offset(10.0)
    cmd, _ = d.tick(torque=60.0, loop_overrun=True)
    assert_handback(cmd)
    assert cmd.causes & Cause.LOOP_OVERRUN and not cmd.exit_requested
    d.run(LIMITS.fallback_hold_s)
    assert d.mode is Mode.PASSIVE
    d.enable = False
    d.run(LIMITS.entry_hold_s)
    d.enable = True
    d.tick()
    assert d.mode is Mode.ACTIVE


# ============================================================================================
# Part B row 9 - address conflict
# ============================================================================================


@pytest.mark.parametrize("engage_first", [False, True])
def test_row9_foreign_frame_with_our_sa_latches_fault_until_restart(engage_first):
    d = Drive()
    if engage_first:
        d.engage()
    cmd, reason = d.tick(foreign_sa_frame=True)
    assert d.mode is Mode.FAULT
    assert_handback(cmd)
    assert cmd.causes & Cause.ADDRESS_CONFLICT and "latched" in reason
    for _ in range(3):
        d.enable = False
        d.run(1.5)
        d.enable = True
        cmd, _ = d.tick()
        assert d.mode is Mode.FAULT and cmd.causes & Cause.ADDRESS_CONFLICT
    d.state = initial_state()  # restart
    d.engage()


# ============================================================================================
# Part B row 10 - policy hang / stale proposal
# ============================================================================================


def test_row10_stale_or_missing_policy_output_hands_back():
    d = Drive()
    d.engage()
    fresh = PolicyProposal(50.0, 0.0, 0, 10_000, d.t + 0.01 - LIMITS.policy_max_age_s)
    d.tick(proposal=fresh)
    assert d.mode is Mode.ACTIVE
    old = PolicyProposal(50.0, 0.0, 0, 10_001, d.t + 0.01 - LIMITS.policy_max_age_s - 1e-6)
    cmd, reason = d.tick(proposal=old)
    assert_handback(cmd) and "policy output age" in reason
    d = Drive()
    d.engage()
    cmd, _ = d.tick(proposal=None)
    assert_handback(cmd) and cmd.causes & Cause.POLICY_STALE
    d = Drive()
    d.engage()
    cmd, _ = d.tick(proposal=PolicyProposal(50.0, 0.0, 0, 7, d.t + 1.0))  # from the future
    assert_handback(cmd)


# ============================================================================================
# Entry / stay-active conditions (driver overrides, window) and hand-back styles
# ============================================================================================


@pytest.mark.parametrize(
    "override",
    [
        {"brake_switch": 1.0},
        {"brake_pedal_pct": 0.4},
        {"clutch_switch": 1.0},
        {"kickdown_switch": 1.0},
        {"abs_asr_active": 1.0},
    ],
)
def test_entry_driver_override_hands_back_and_blocks_entry(override):
    d = engaged_with_offset(10.0)
    cmd, _ = d.tick(torque=60.0, **override)
    assert_handback(cmd)
    assert cmd.causes & Cause.DRIVER_OVERRIDE
    d.enable = False
    d.run(1.5, **override)
    d.enable = True
    cmd, _ = d.tick(**override)
    assert d.mode is Mode.PASSIVE


def test_entry_brake_kept_active_when_configured():
    lim = Limits(brake_hands_back=False)
    d = Drive(limits=lim, accel_pedal_pct=0.0)
    d.engage()
    d.run(0.5, torque=60.0, brake=-1.0)
    cmd, _ = d.tick(torque=60.0, brake=-1.0, brake_switch=1.0, brake_pedal_pct=30.0)
    assert d.mode is Mode.ACTIVE
    assert torque_of(cmd) <= 50.0  # no positive authority while the driver brakes
    assert cmd.brake_accel_mps2 is None  # and no brake demand of ours on top
    cmd, _ = d.run(0.5, torque=30.0, brake_switch=1.0, brake_pedal_pct=30.0)
    assert torque_of(cmd) == 30.0  # less torque than the driver is still allowed


def test_soft_handback_ramps_to_the_driver_then_disables_override():
    d = engaged_with_offset(10.0)
    d.enable = False
    torques = []
    while d.mode is Mode.ACTIVE:
        cmd, reason = d.tick(torque=60.0, gear=1)
        if d.mode is Mode.ACTIVE:
            torques.append(torque_of(cmd))
            assert cmd.gear_request is GearRequest.HOLD  # no new shift request
            assert cmd.causes & Cause.DRIVER_RELEASE
    assert torques == [58.0, 56.0, 54.0, 52.0]
    assert_handback(cmd)
    assert "soft hand-back complete" in reason
    assert d.state.stats.soft_handbacks == 1


def test_soft_handback_times_out():
    lim = Limits(rate_toward_pct_per_s=1.0)
    d = Drive(limits=lim)
    d.engage()
    d.run(0.3, torque=60.0)
    d.enable = False
    steps = 0
    while d.mode is Mode.ACTIVE:
        cmd, reason = d.tick(torque=60.0)
        steps += 1
        if d.mode is Mode.ACTIVE:  # 1 %/s: 0.01 %-pt per step (plus one grid step)
            assert torque_of(cmd) >= 60.0 - 0.01 * steps - TORQUE_RESOLUTION_PCT - 1e-9
    assert steps == round(lim.soft_handback_max_s / d.dt) + 1
    assert "timed out" in reason


def test_release_request_hands_back_softly_and_blocks_reentry():
    d = engaged_with_offset(4.0)
    d.tick(torque=54.0, release_requested=True)
    cmd, _ = d.run(0.1, torque=54.0, release_requested=True)
    assert d.mode is Mode.PASSIVE
    assert_handback(cmd)
    d.enable = False
    d.run(1.5, release_requested=True)
    d.enable = True
    _, reason = d.tick(release_requested=True)
    assert d.mode is Mode.PASSIVE and "release requested" in reason


@pytest.mark.parametrize(
    ("speed_kph", "allowed"),
    [(19.99, False), (20.0, True), (20.01, True), (99.99, True), (100.0, True), (100.01, False)],
)
def test_entry_speed_window_boundaries(speed_kph, allowed):
    gear = 3.0 if speed_kph < 50 else 9.0
    over = {
        "vehicle_speed_kph": speed_kph,
        "output_shaft_speed_rpm": shaft_rpm_at(speed_kph),
        "current_gear": gear,
    }
    d = Drive(**over)
    d.run(1.2)
    d.enable = True
    cmd, reason = d.tick()
    assert (d.mode is Mode.ACTIVE) is allowed, reason
    if not allowed:
        assert cmd.causes & Cause.SPEED_WINDOW


def test_entry_speed_window_can_be_opened_for_stop_and_go():
    lim = Limits(active_speed_min_kph=0.0)
    low = {"vehicle_speed_kph": 5.0, "output_shaft_speed_rpm": shaft_rpm_at(5.0)}
    d = Drive(limits=lim, current_gear=1.0, engine_speed_rpm=1350.0, **low)
    d.engage()
    d = Drive(current_gear=1.0, engine_speed_rpm=1350.0, **low)
    d.run(1.2)
    d.enable = True
    cmd, _ = d.tick()
    assert d.mode is Mode.PASSIVE and cmd.causes & Cause.SPEED_WINDOW


def test_clock_going_backwards_or_nan_hands_back():
    d = Drive()
    d.engage()
    state_before = d.state
    new, cmd, reason = step(d.state, make_inputs(d.t - 0.001, eco_enable=True), None, LIMITS)
    assert_handback(cmd)
    assert "clock" in reason
    assert new.mode is Mode.FALLBACK and cmd.mode is Mode.FALLBACK
    d2 = Drive()
    d2.engage()
    new, cmd, _ = step(d2.state, make_inputs(math.nan, eco_enable=True), None, LIMITS)
    assert_handback(cmd)
    assert cmd.causes & Cause.CLOCK and new.mode is Mode.FALLBACK
    assert new.now_s == d2.state.now_s  # time of the state does not move
    assert state_before.mode is Mode.ACTIVE


# ============================================================================================
# Every mode x every combination of boolean conditions
# ============================================================================================

CONDITIONS = (
    "stale",
    "brake",
    "send_failed",
    "bus_lost",
    "foreign_sa",
    "overrun",
    "model_verified",
    "eco_enable",
    "policy_bad",
)


def _start_states() -> dict[str, Drive]:
    passive = Drive()
    passive.run(1.2)  # healthy, switch off: an edge would be accepted
    active = engaged_with_offset(10.0)
    fallback = engaged_with_offset(10.0)
    fallback.tick(torque=60.0, loop_overrun=True)
    fault = Drive()
    fault.tick(foreign_sa_frame=True)
    assert (passive.mode, active.mode, fallback.mode, fault.mode) == (
        Mode.PASSIVE,
        Mode.ACTIVE,
        Mode.FALLBACK,
        Mode.FAULT,
    )
    return {"PASSIVE": passive, "ACTIVE": active, "FALLBACK": fallback, "FAULT": fault}


def _expected(start: Mode, c: dict[str, bool]) -> Mode:
    """Independent statement of the transition rules."""
    if start is Mode.FAULT or c["foreign_sa"] or not c["model_verified"]:
        return Mode.FAULT  # (the model was verified before in every start state)
    if c["stale"] or c["brake"] or c["bus_lost"] or c["overrun"]:
        return Mode.FALLBACK if start is Mode.ACTIVE else start
    if start is Mode.ACTIVE:
        return Mode.ACTIVE
    if start is Mode.PASSIVE and c["eco_enable"] and not c["policy_bad"]:
        return Mode.ACTIVE if not c["send_failed"] else Mode.PASSIVE
    return start


def test_every_mode_times_every_combination_of_conditions():
    starts = _start_states()
    checked = 0
    for name, drive in starts.items():
        for combo in itertools.product((False, True), repeat=len(CONDITIONS)):
            c = dict(zip(CONDITIONS, combo))
            t = drive.t + 0.01
            over = {}
            if c["stale"]:
                over["driver_demand_pct"] = Reading(50.0, 1.0)
            if c["brake"]:
                over["brake_switch"] = 1.0
            inp = make_inputs(
                t,
                eco_enable=c["eco_enable"],
                model_verified=c["model_verified"],
                send_failed=c["send_failed"],
                bus_lost=c["bus_lost"],
                foreign_sa_frame=c["foreign_sa"],
                loop_overrun=c["overrun"],
                **over,
            )
            proposal = PolicyProposal(math.nan if c["policy_bad"] else 60.0, 0.0, 0, 999_999, t)
            new, cmd, reason = step(drive.state, inp, proposal, LIMITS)
            want = _expected(drive.mode, c)
            assert new.mode is want, (name, c, reason)
            assert cmd.mode is want
            assert command_in_envelope(cmd, inp, LIMITS), (name, c)
            assert cmd.exit_requested is c["bus_lost"], (name, c)
            if want is not Mode.ACTIVE:
                assert_handback(cmd)
            elif drive.mode is Mode.PASSIVE:  # just entered: bumpless, at the driver's demand
                assert torque_of(cmd) == 50.0
            elif not c["eco_enable"]:  # soft hand-back: 2 %-pt towards the driver
                assert torque_of(cmd) == 58.0 and cmd.causes & Cause.DRIVER_RELEASE
            elif c["policy_bad"]:  # safe value in the same call
                assert torque_of(cmd) == 50.0
                assert cmd.gear_request is GearRequest.TAKE_NO_ACTION
            else:
                assert torque_of(cmd) == 60.0
            if want is Mode.FAULT and name != "FAULT":
                assert new.fault_causes
            checked += 1
    assert checked == 4 * 2 ** len(CONDITIONS)


def test_fault_latches_whatever_follows():
    fault = _start_states()["FAULT"]
    for combo in itertools.product((False, True), repeat=4):
        enable, model, overrun, policy_bad = combo
        d = Drive()
        d.state, d.t = fault.state, fault.t
        for _ in range(5):
            d.enable = not d.enable if enable else False
            cmd, _ = d.tick(
                model_verified=model,
                loop_overrun=overrun,
                torque=math.nan if policy_bad else 55.0,
            )
            assert d.mode is Mode.FAULT
            assert_handback(cmd)


# ============================================================================================
# Boundary sweeps (opendbc style)
# ============================================================================================


def test_sweep_torque_request_around_the_authority_band():
    lim = Limits(rate_away_pct_per_s=10_000.0, rt_max_delta_pct=125.0)  # settle in one step
    d = Drive(limits=lim, dt=0.1)
    d.engage()
    base = d.state
    driver = 50.0
    lo, hi = driver - lim.authority_down_pct, driver + lim.authority_up_pct
    x = lo - 2.0
    while x <= hi + 2.0:
        d.state = base
        cmd, _ = d.tick(torque=x)
        clamped = min(hi, max(lo, x))
        grid = clamped / TORQUE_RESOLUTION_PCT  # rounded towards the driver's demand
        want = (math.floor(grid) if clamped >= driver else math.ceil(grid)) * TORQUE_RESOLUTION_PCT
        assert torque_of(cmd) == pytest.approx(want), x
        assert lo <= torque_of(cmd) <= hi
        x += TORQUE_RESOLUTION_PCT / 2


@pytest.mark.parametrize("dt", [0.01, 0.05, 0.1])
def test_sweep_rate_limit_per_call(dt):
    d = Drive(dt=dt)
    d.engage()
    for target in (60.0, 45.0, 70.0, 10.0, 50.0):
        for _ in range(8):
            before = d.state.torque_offset_pct
            cmd, _ = d.tick(torque=target)
            after = torque_of(cmd) - 50.0
            grow = abs(after) - abs(before)
            if grow > 0:
                assert grow <= LIMITS.rate_away_pct_per_s * dt + 1e-9
            else:
                assert -grow <= LIMITS.rate_toward_pct_per_s * dt + 1e-9


def test_sweep_brake_demand_limit():
    d = Drive(accel_pedal_pct=0.0, dt=0.1)
    d.engage()
    d.run(2.0, brake=-1.0)
    base = d.state
    for b in (-1.49, -1.5, -1.51, -3.0, -15.687):
        d.state = base
        cmd, _ = d.run(1.0, brake=b)
        assert cmd.brake_accel_mps2 == pytest.approx(max(b, -1.5), abs=1 / 2048)
        assert cmd.brake_accel_mps2 >= LIMITS.brake_min_accel_mps2


def test_sweep_predicted_engine_speed_window():
    lo = LIMITS.idle_speed_rpm + LIMITS.shift_rpm_margin_rpm
    hi = LIMITS.max_engine_speed_rpm - LIMITS.shift_rpm_margin_rpm
    r9, r7 = LIMITS.gear_ratios[8], LIMITS.gear_ratios[6]
    for rpm_after, ok in ((lo - 0.01, False), (lo, True), (lo + 0.01, True)):
        why = shift_block_reason(1, 8, False, rpm_after / r9, None, LIMITS)
        assert (why is None) is ok, (rpm_after, why)
    for rpm_after, ok in ((hi - 0.01, True), (hi, True), (hi + 0.01, False)):
        why = shift_block_reason(-1, 8, False, rpm_after / r7, None, LIMITS)
        assert (why is None) is ok, (rpm_after, why)
    assert predicted_engine_speed_rpm(1000.0, 1, LIMITS) == 11706.0


def test_shift_block_reason_in_process_and_stale_data():
    shaft = shaft_rpm_at(60.0)
    assert shift_block_reason(1, 8, False, shaft, None, LIMITS) is None
    assert shift_block_reason(1, 8, True, shaft, None, LIMITS) == "shift in process"
    assert "not fresh" in shift_block_reason(1, None, False, shaft, None, LIMITS)
    assert "not -1 or +1" in shift_block_reason(2, 8, False, shaft, None, LIMITS)


def test_sweep_shift_dwell():
    shaft = shaft_rpm_at(60.0)
    for since, ok in ((None, True), (0.0, False), (2.999, False), (3.0, True), (3.001, True)):
        assert (shift_block_reason(1, 8, False, shaft, since, LIMITS) is None) is ok, since


def test_sweep_policy_age():
    d = Drive()
    d.engage()
    base = d.state
    for age, ok in ((0.0, True), (0.199, True), (0.2, True), (0.2001, False)):
        d.state = base
        t = d.t + 0.01
        d.t = t - 0.01
        d.tick(proposal=PolicyProposal(55.0, 0.0, 0, 123, t - age))
        assert (d.mode is Mode.ACTIVE) is ok, age
        d.t = t - 0.01


def test_sweep_send_failures_and_policy_counts_follow_limits():
    lim = Limits(send_failures_max=3, policy_bad_consecutive_max=4)
    d = Drive(limits=lim)
    d.engage()
    d.tick(send_failed=True)
    d.tick(send_failed=True)
    assert d.mode is Mode.ACTIVE
    d.tick(send_failed=True)
    assert d.mode is Mode.FALLBACK
    d = Drive(limits=lim)
    d.engage()
    for _ in range(3):
        d.tick(torque=math.nan)
    assert d.mode is Mode.ACTIVE
    d.tick(torque=math.nan)
    assert d.mode is Mode.FAULT


# ============================================================================================
# API: configuration, helper functions
# ============================================================================================


def test_limits_defaults_are_the_documented_values():
    assert LIMITS.gear_ratios == (11.706, 8.20, 6.06, 4.49, 3.32, 2.46, 1.82, 1.35, 1.00, 0.74)
    assert LIMITS.final_drive_ratio == 4.33
    assert (LIMITS.idle_speed_rpm, LIMITS.max_engine_speed_rpm) == (600.0, 2500.0)
    periods = {p: LIMITS.period_s(p) for p in Pgn}
    assert periods == {
        Pgn.EEC1: 0.020,
        Pgn.EEC2: 0.050,
        Pgn.ETC1: 0.010,
        Pgn.ETC2: 0.100,
        Pgn.CCVS1: 0.100,
        Pgn.EBC1: 0.100,
        Pgn.LFE1: 0.100,
        Pgn.ACCS: 0.020,
        Pgn.EEC3: 0.250,
    }
    assert Limits(eec1_period_s=0.01).stale_after_s(Pgn.EEC1) == pytest.approx(0.03)
    assert Limits() == LIMITS  # cached tables do not break equality


@pytest.mark.parametrize(
    ("kw", "field_name"),
    [
        ({"etc1_period_s": 0.0}, "etc1_period_s"),
        ({"stale_factor": 0.5}, "stale_factor"),
        ({"invalid_hold_periods": 3.0}, "invalid_hold_periods"),
        ({"torque_max_pct": 130.0}, "torque_max_pct"),
        ({"authority_up_pct": 10.1}, "authority_up_pct"),
        ({"torque_min_pct": 100.0}, "torque_min_pct"),
        ({"brake_min_accel_mps2": 0.5}, "brake_min_accel_mps2"),
        ({"gear_ratios": ()}, "gear_ratios"),
        ({"gear_ratios": (3.0, 3.0)}, "gear_ratios[1]"),
        ({"gear_ratios": (3.0, -1.0)}, "gear_ratios[1]"),
        ({"shift_rpm_margin_rpm": 1000.0}, "shift_rpm_margin_rpm"),
        ({"active_speed_min_kph": 120.0}, "active_speed_min_kph"),
        ({"counter_strikes_max": 0}, "counter_strikes_max"),
        ({"policy_max_age_s": math.nan}, "policy_max_age_s"),
        ({"entry_hold_s": -1.0}, "entry_hold_s"),
    ],
)
def test_limits_validation_names_the_bad_field(kw, field_name):
    with pytest.raises(
        ValueError, match=rf"Limits\.{field_name.replace('[', '.').replace(']', '.')}"
    ):
        Limits(**kw)


def test_handback_command_and_reason_code():
    cmd = handback_command(Mode.FALLBACK, Cause.STALE_INPUT | Cause.BUS_LOSS, True)
    assert cmd.is_handback and cmd.exit_requested
    assert cmd.reason_code == 1
    assert handback_command(Mode.PASSIVE).reason_code == 0
    assert int(Cause.DRIVER_RELEASE) < 1 << 16  # fits EcoStatus.EcoFaultFlags


def test_envelope_rejects_what_the_supervisor_never_sends():
    inp = make_inputs(1.0, eco_enable=True)
    ok = step(initial_state(), inp, None, LIMITS)[1]
    assert command_in_envelope(ok, inp, LIMITS)
    active = dict(
        mode=Mode.ACTIVE,
        override_mode=OverrideMode.TORQUE_CONTROL,
        engine_torque_pct=60.0,
        brake_accel_mps2=None,
        gear_request=GearRequest.HOLD,
    )
    from controller.supervisor import Command

    assert command_in_envelope(Command(**active), inp, LIMITS)
    bad = [
        {"engine_torque_pct": 70.125},  # above driver + 20
        {"engine_torque_pct": 60.1},  # off the 0.125 % grid
        {"engine_torque_pct": math.nan},
        {"override_mode": OverrideMode.SPEED_TORQUE_LIMIT},
        {"mode": Mode.PASSIVE},
        {"brake_accel_mps2": -1.0},  # accelerator pressed (40 %)
        {"gear_request": GearRequest.DOWNSHIFT_1},  # 7th: 2519 rpm
    ]
    assert command_in_envelope(
        Command(**{**active, "gear_request": GearRequest.UPSHIFT_1}), inp, LIMITS
    )
    shifting = make_inputs(1.0, eco_enable=True, shift_in_process=1.0)
    up = Command(**{**active, "gear_request": GearRequest.UPSHIFT_1})
    assert not command_in_envelope(up, shifting, LIMITS)
    for change in bad:
        assert not command_in_envelope(Command(**{**active, **change}), inp, LIMITS), change
    stale = make_inputs(1.0, engine_speed_rpm=Reading(1868.0, 0.5))
    assert not command_in_envelope(Command(**active), stale, LIMITS)
    assert command_in_envelope(handback_command(Mode.FAULT), stale, LIMITS)


def test_shift_rpm_window_is_checked_in_the_direction_the_shift_moves_the_engine():
    """A downshift below idle is harmless (the clutch slips), an upshift above the maximum
    lowers the speed: only overspeed blocks a downshift and only lugging blocks an upshift."""
    from controller.supervisor import shift_block_reason

    lim = Limits(shift_rpm_margin_rpm=0.0)
    # standstill in gear 5: downshift to 4 predicts 0 rpm -> allowed; upshift to 6 -> blocked
    assert shift_block_reason(-1, 5.0, False, 0.0, None, lim) is None
    assert "outside" in shift_block_reason(+1, 5.0, False, 0.0, None, lim)
    # output shaft so fast that gear 4 would overspeed: downshift blocked, upshift from 3 fine
    shaft = 2600.0 / lim.gear_ratios[3]
    assert "outside" in shift_block_reason(-1, 5.0, False, shaft, None, lim)
    assert shift_block_reason(+1, 3.0, False, shaft, None, lim) is None
