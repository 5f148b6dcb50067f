"""Safety supervisor: the small pure state machine between the policy and the CAN bus.

The control loop calls :func:`step` once per control period (and may call it on every 10 ms TSC1
tick as well). It passes what it decoded from the bus (:class:`SupervisorInputs`, every critical
value with its age and validity), what the policy proposes (:class:`PolicyProposal`) and the
configuration (:class:`Limits`). It gets back the new state, the :class:`Command` it may encode
and send, and a human-readable ``reason`` to log on mode changes.

Why a pure function: the supervisor is the one part that must be right, so it reads no clock,
touches no bus, does no logging and keeps no hidden state. Time enters only as
``inputs.now_s``; everything it remembers is in the immutable :class:`SupervisorState`. The
same sequence of inputs gives the same commands, which is what the tests, the log replays and
the fuzzers rely on.

Modes (docs/safety.md, ``docs/design/safety_anchors.md`` part B):

* ``PASSIVE``: the default. Hand-back command: TSC1 override disabled (00b), TC1 "take no
  action", XBR inactive. The driver's demand reaches the engine unchanged.
* ``ACTIVE``: entered only on a rising edge of the driver's eco-enable switch after every entry
  condition has held for ``Limits.entry_hold_s``. The policy's proposal is passed through the
  envelope: torque control (10b) inside an authority band around the driver's demand, rate
  limits, XBR limits and shift interlocks.
* ``FALLBACK``: a hard hand-back (R-hard) in the same call, then PASSIVE after
  ``Limits.fallback_hold_s``. Re-entry needs a healthy period and a new rising edge.
* ``FAULT``: latched (address conflict, lost model verification, repeated bad policy output);
  only a restart (:func:`initial_state`) clears it.

:func:`command_in_envelope` checks a command against the stateless part of the same envelope,
so whole-controller fuzz tests can check every frame the controller sends.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

# --- J1939 constants (not configuration: they are properties of the messages) ---------------

#: TSC1 SPN 518 + SPN 4191: 1 %/bit plus a 0.125 %/bit fractional part.
TORQUE_RESOLUTION_PCT = 0.125
#: TSC1 SPN 518 range, % of the engine reference torque (EC1 SPN 544).
TORQUE_RANGE_PCT = (-125.0, 125.0)
#: XBR SPN 2920 resolution and lower end, m/s^2.
XBR_RESOLUTION_MPS2 = 1.0 / 2048.0
XBR_MIN_MPS2 = -15.687

_EPS = 1e-9


# --- enums --------------------------------------------------------------------------------------


class Mode(enum.IntEnum):
    """Supervisor mode; the values are the DBC's ``EcoStatus.EcoMode`` raw values."""

    PASSIVE = 0
    ACTIVE = 1
    FALLBACK = 2
    FAULT = 3


class OverrideMode(enum.IntEnum):
    """TSC1 SPN 695 Engine Override Control Mode (raw values)."""

    DISABLED = 0b00
    SPEED_CONTROL = 0b01
    TORQUE_CONTROL = 0b10
    SPEED_TORQUE_LIMIT = 0b11


class GearRequest(enum.IntEnum):
    """TC1 SPN 525 Transmission Requested Gear: the raw values the supervisor may send."""

    TAKE_NO_ACTION = 0xFF
    HOLD = 0xFD
    UPSHIFT_1 = 0xF9
    DOWNSHIFT_1 = 0xF7


class SignalStatus(enum.Enum):
    """Validity of one decoded value, as the loop classifies it.

    Map the codec's :class:`controller.j1939.Status` as VALID -> VALID, NOT_AVAILABLE ->
    NOT_AVAILABLE, ERROR -> ERROR and RESERVED / SPECIFIC -> IMPLAUSIBLE. Anything that is not
    ``SignalStatus.VALID`` (including a codec enum passed by mistake) counts as not valid.
    """

    VALID = "valid"
    NOT_AVAILABLE = "not_available"
    ERROR = "error"
    IMPLAUSIBLE = "implausible"


class Pgn(enum.IntEnum):
    """Parameter groups the supervisor knows, by PGN. Names match the DBC message names."""

    EEC1 = 61444
    EEC2 = 61443
    ETC1 = 61442
    ETC2 = 61445
    CCVS1 = 65265
    EBC1 = 61441
    LFE1 = 65266
    ACCS = 61485
    EEC3 = 65247


#: PGNs whose loss or corruption hands back (they carry the critical signals below).
CRITICAL_PGNS = frozenset({Pgn.EEC1, Pgn.EEC2, Pgn.ETC1, Pgn.ETC2, Pgn.CCVS1, Pgn.EBC1})


class Cause(enum.IntFlag):
    """Why the supervisor is not (fully) active. 16 bits: the DBC's ``EcoStatus.EcoFaultFlags``."""

    NONE = 0
    STALE_INPUT = 1 << 0
    INVALID_INPUT = 1 << 1
    FRAME_INTEGRITY = 1 << 2
    DRIVER_OVERRIDE = 1 << 3
    SPEED_WINDOW = 1 << 4
    SPEED_MISMATCH = 1 << 5
    POLICY_STALE = 1 << 6
    POLICY_INVALID = 1 << 7
    POLICY_FAULT = 1 << 8
    SEND_FAILURE = 1 << 9
    BUS_LOSS = 1 << 10
    ADDRESS_CONFLICT = 1 << 11
    LOOP_OVERRUN = 1 << 12
    MODEL_NOT_VERIFIED = 1 << 13
    CLOCK = 1 << 14
    DRIVER_RELEASE = 1 << 15


# --- configuration ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """Every number the supervisor enforces, with the documented default (docs/safety.md).

    Rates are per second and are integrated over the time between calls (capped at
    ``control_period_s``), so calling :func:`step` at 10 ms or at 100 ms gives the same limits.
    """

    # timing ---------------------------------------------------------------------------------
    control_period_s: float = 0.1
    """Policy period. Also the cap on the time step used to integrate rate limits."""
    eec1_period_s: float = 0.020
    """Nominal EEC1 period (DBC ``GenMsgCycleTime`` 20 ms)."""
    eec2_period_s: float = 0.050
    """Nominal EEC2 period (50 ms)."""
    etc1_period_s: float = 0.010
    """Nominal ETC1 period (10 ms)."""
    etc2_period_s: float = 0.100
    """Nominal ETC2 period (100 ms)."""
    ccvs1_period_s: float = 0.100
    """Nominal CCVS1 period (100 ms)."""
    ebc1_period_s: float = 0.100
    """Nominal EBC1 period (100 ms)."""
    lfe1_period_s: float = 0.100
    """Nominal LFE1 period (100 ms). Not critical: for the loop's own freshness checks."""
    accs_period_s: float = 0.020
    """Nominal ACCS period (20 ms). Not critical here: for the loop's own freshness checks."""
    eec3_period_s: float = 0.250
    """Nominal EEC3 period (250 ms). Not critical here: for the loop's own freshness checks."""
    stale_factor: float = 3.0
    """A reading older than ``stale_factor`` x its PGN period is stale (Part B row 1)."""
    invalid_hold_periods: float = 1.5
    """An invalid sample is replaced by the last good one only if that good sample is at most
    this many periods older, and the invalid sample itself at most this old: one bad sample in a
    row is bridged, two are not (Part B row 2). 1.5 leaves half a period for jitter."""
    fallback_hold_s: float = 0.05
    """Time FALLBACK is reported before PASSIVE (5 TSC1 frames of 00b at 10 ms)."""
    entry_hold_s: float = 1.0
    """Entry conditions must hold this long before an enable edge is accepted, counted again
    from every hand-back (re-entry only after a healthy period)."""
    soft_handback_max_s: float = 1.0
    """A soft hand-back that has not converged on the driver's demand by then ends anyway."""

    # torque envelope (TSC1, % of the engine reference torque) -----------------------------
    torque_min_pct: float = 0.0
    """Lowest torque request. Engines accept 0..125 %; negative values are for retarders."""
    torque_max_pct: float = 100.0
    """Highest torque request: 100 % is the reference (peak) torque; more is meaningless."""
    authority_up_pct: float = 20.0
    """The request may exceed the driver's demand (EEC1 SPN 512) by at most this."""
    authority_down_pct: float = 40.0
    """The request may undercut the driver's demand by at most this (Part B row 6)."""
    rate_away_pct_per_s: float = 50.0
    """Growth of |request - driver demand|: 0.5 %-pt per 10 ms (Part B row 6, "ramp up slow")."""
    rate_toward_pct_per_s: float = 200.0
    """Return towards the driver's demand: 2 %-pt per 10 ms (Part B R-soft, "ramp down fast")."""
    rt_window_s: float = 0.25
    """Real-time window (panda ``MAX_RT_INTERVAL``): a tumbling window on the offset."""
    rt_max_delta_pct: float = 15.0
    """Offset growth allowed per real-time window; 20 % above the nominal 12.5 %-pt."""

    # brake (XBR) --------------------------------------------------------------------------------
    brake_min_accel_mps2: float = -1.5
    """Strongest external deceleration demand the policy may ask for."""
    brake_apply_jerk_mps3: float = 2.5
    """Brake demand may get stronger at most this fast (ISO 15622 ACC jerk figure)."""
    brake_release_jerk_mps3: float = 5.0
    """Brake demand may get weaker at most this fast while the policy is in control."""
    xbr_max_accel_pedal_pct: float = 0.0
    """No brake demand while the accelerator pedal (EEC2 SPN 91) is above this."""

    # driver overrides and operating window -----------------------------------------------------
    brake_hands_back: bool = True
    """Service brake applied (CCVS1 SPN 597, EBC1 SPN 521) = driver override -> R-hard, as in
    Part B. False: stay ACTIVE while braking but with no added torque and no XBR."""
    brake_pedal_pressed_pct: float = 0.0
    """Brake pedal position above this counts as braking."""
    active_speed_min_kph: float = 20.0
    """ACTIVE only at or above this wheel-based speed (Part B's example window)."""
    active_speed_max_kph: float = 100.0
    """ACTIVE only at or below this wheel-based speed."""
    speed_mismatch_max_mps: float = 2.0
    """Wheel speed vs output-shaft speed disagreement that hands back (panda MAX_SPEED_DELTA)."""

    # plausibility ------------------------------------------------------------------------------
    vehicle_speed_plausible_max_kph: float = 150.0
    """Above this the wheel-based speed is implausible (top gear at max rpm is ~146 km/h)."""
    vehicle_speed_max_rate_kph_per_s: float = 30.0
    """Larger jumps between good samples are implausible (Part B: 3 km/h per 100 ms)."""
    engine_speed_plausible_max_rpm: float = 3000.0
    """Above this the engine speed is implausible (Part B row 2)."""
    gear_plausible_min: int = -2
    """Lowest plausible current gear (two reverse gears)."""

    # drivetrain and shift interlocks ----------------------------------------------------------
    gear_ratios: tuple[float, ...] = (11.706, 8.20, 6.06, 4.49, 3.32, 2.46, 1.82, 1.35, 1.00, 0.74)
    """Forward gear ratios, first gear first (Eaton Fuller RTLO-12610B)."""
    final_drive_ratio: float = 4.33
    """Axle ratio, for the wheel vs output-shaft speed cross-check."""
    wheel_radius_m: float = 0.498
    """Dynamic wheel radius (paper Table 1), for the same cross-check."""
    idle_speed_rpm: float = 600.0
    """Engine idle speed."""
    max_engine_speed_rpm: float = 2500.0
    """Governed maximum engine speed."""
    shift_rpm_margin_rpm: float = 200.0
    """Predicted post-shift speed must lie in [idle + margin, max - margin] (Part B row 6)."""
    shift_dwell_s: float = 3.0
    """Minimum time between shift requests, and after any observed gear change."""
    shift_ack_timeout_s: float = 0.5
    """A shift request is repeated until the TCM reports a shift or a new gear, at most this."""

    # integrity -------------------------------------------------------------------------------
    counter_strikes_max: int = 5
    """panda-style strike counter (+1 bad counter/checksum, -1 good frame): invalid at this."""
    wrong_dlc_consecutive_max: int = 3
    """This many consecutive wrong-length frames of a critical PGN count as stale."""
    send_failures_max: int = 2
    """Consecutive steps with a failed send that hand back and ask the loop to exit."""
    policy_max_age_s: float = 0.2
    """A proposal older than this (two policy periods) is stale (Part B row 10)."""
    policy_bad_consecutive_max: int = 3
    """This many consecutive invalid proposals latch FAULT."""
    policy_bad_window_max: int = 5
    """This many invalid proposals within ``policy_bad_window_s`` latch FAULT."""
    policy_bad_window_s: float = 1.0
    """Window for ``policy_bad_window_max``."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "gear_ratios":
                continue
            if isinstance(v, bool):
                continue
            _require(isinstance(v, (int, float)) and math.isfinite(v), f.name, v, "a finite number")
        for name in (
            "control_period_s",
            "eec1_period_s",
            "eec2_period_s",
            "etc1_period_s",
            "etc2_period_s",
            "ccvs1_period_s",
            "ebc1_period_s",
            "lfe1_period_s",
            "accs_period_s",
            "eec3_period_s",
            "rt_window_s",
            "rt_max_delta_pct",
            "rate_away_pct_per_s",
            "rate_toward_pct_per_s",
            "brake_apply_jerk_mps3",
            "brake_release_jerk_mps3",
            "final_drive_ratio",
            "wheel_radius_m",
            "idle_speed_rpm",
            "policy_max_age_s",
            "policy_bad_window_s",
            "speed_mismatch_max_mps",
            "vehicle_speed_max_rate_kph_per_s",
        ):
            _require(getattr(self, name) > 0, name, getattr(self, name), "> 0")
        for name in (
            "fallback_hold_s",
            "entry_hold_s",
            "soft_handback_max_s",
            "shift_dwell_s",
            "shift_ack_timeout_s",
            "shift_rpm_margin_rpm",
            "authority_up_pct",
            "authority_down_pct",
            "brake_pedal_pressed_pct",
            "xbr_max_accel_pedal_pct",
            "active_speed_min_kph",
        ):
            _require(getattr(self, name) >= 0, name, getattr(self, name), ">= 0")
        _require(self.stale_factor >= 1, "stale_factor", self.stale_factor, ">= 1")
        _require(
            1 <= self.invalid_hold_periods < self.stale_factor,
            "invalid_hold_periods",
            self.invalid_hold_periods,
            f"in [1, stale_factor={self.stale_factor})",
        )
        lo, hi = TORQUE_RANGE_PCT
        for name in ("torque_min_pct", "torque_max_pct", "authority_up_pct", "authority_down_pct"):
            v = getattr(self, name)
            _require(lo <= v <= hi, name, v, f"within [{lo}, {hi}] %")
            _require(
                abs(v / TORQUE_RESOLUTION_PCT - round(v / TORQUE_RESOLUTION_PCT)) < 1e-9,
                name,
                v,
                f"a multiple of the TSC1 resolution {TORQUE_RESOLUTION_PCT} %",
            )
        _require(
            self.torque_min_pct < self.torque_max_pct,
            "torque_min_pct",
            self.torque_min_pct,
            f"< torque_max_pct={self.torque_max_pct}",
        )
        _require(
            XBR_MIN_MPS2 <= self.brake_min_accel_mps2 < 0,
            "brake_min_accel_mps2",
            self.brake_min_accel_mps2,
            f"in [{XBR_MIN_MPS2}, 0)",
        )
        _require(
            self.active_speed_min_kph < self.active_speed_max_kph,
            "active_speed_min_kph",
            self.active_speed_min_kph,
            f"< active_speed_max_kph={self.active_speed_max_kph}",
        )
        _require(
            self.active_speed_max_kph <= self.vehicle_speed_plausible_max_kph,
            "active_speed_max_kph",
            self.active_speed_max_kph,
            f"<= vehicle_speed_plausible_max_kph={self.vehicle_speed_plausible_max_kph}",
        )
        r = self.gear_ratios
        _require(
            isinstance(r, tuple) and len(r) >= 1,
            "gear_ratios",
            r,
            "a non-empty tuple (first gear first)",
        )
        for i, x in enumerate(r):
            _require(
                isinstance(x, (int, float)) and math.isfinite(x) and x > 0,
                f"gear_ratios[{i}]",
                x,
                "a finite ratio > 0",
            )
        for i in range(1, len(r)):
            _require(
                r[i] < r[i - 1], f"gear_ratios[{i}]", r[i], f"< gear_ratios[{i - 1}]={r[i - 1]}"
            )
        _require(
            self.idle_speed_rpm + self.shift_rpm_margin_rpm
            < self.max_engine_speed_rpm - self.shift_rpm_margin_rpm,
            "shift_rpm_margin_rpm",
            self.shift_rpm_margin_rpm,
            f"small enough that idle + margin < max - margin (idle {self.idle_speed_rpm}, "
            f"max {self.max_engine_speed_rpm})",
        )
        _require(
            self.max_engine_speed_rpm <= self.engine_speed_plausible_max_rpm,
            "max_engine_speed_rpm",
            self.max_engine_speed_rpm,
            f"<= engine_speed_plausible_max_rpm={self.engine_speed_plausible_max_rpm}",
        )
        for name in (
            "counter_strikes_max",
            "wrong_dlc_consecutive_max",
            "send_failures_max",
            "policy_bad_consecutive_max",
            "policy_bad_window_max",
        ):
            v = getattr(self, name)
            _require(isinstance(v, int) and v >= 1, name, v, "an integer >= 1")
        _require(
            isinstance(self.gear_plausible_min, int) and self.gear_plausible_min <= 0,
            "gear_plausible_min",
            self.gear_plausible_min,
            "an integer <= 0",
        )
        # Cached lookup tables (not fields: derived, never overridden, ignored by eq/repr).
        periods = {pgn: getattr(self, f"{pgn.name.lower()}_period_s") for pgn in Pgn}
        object.__setattr__(self, "_period_by_pgn", periods)
        object.__setattr__(
            self, "_stale_by_pgn", {pgn: self.stale_factor * x for pgn, x in periods.items()}
        )

    @property
    def n_gears(self) -> int:
        """Number of forward gears."""
        return len(self.gear_ratios)

    def period_s(self, pgn: Pgn) -> float:
        """Nominal period of ``pgn``."""
        return self._period_by_pgn[pgn]

    def stale_after_s(self, pgn: Pgn) -> float:
        """Age above which a reading of ``pgn`` is stale (``stale_factor`` x period)."""
        return self._stale_by_pgn[pgn]


def _require(ok: bool, name: str, value: object, what: str) -> None:
    if not ok:
        raise ValueError(f"Limits.{name} = {value!r}: must be {what}")


# --- inputs -------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Reading:
    """One decoded value with the age of the frame it came from.

    ``age_s`` is ``now_s`` minus the receive time of the latest frame that carried the signal,
    whether its value was valid or not; frames rejected by the codec (wrong length, counter,
    checksum) must not refresh it. A signal never received has ``age_s = math.inf``.
    Booleans (switches, shift in process) are 1.0 for on / active and 0.0 for off.
    """

    value: float
    age_s: float
    status: SignalStatus = SignalStatus.VALID


@dataclass(frozen=True, slots=True)
class FrameHealth:
    """Cumulative frame counts of one PGN since the controller started (the codec's counters).

    The supervisor works on the increase since its previous call, so the loop may call it at
    any rate without losing counts.
    """

    good_frames: int = 0
    """Frames accepted (right length, counter and checksum where the message has them)."""
    wrong_dlc_frames: int = 0
    """Frames rejected for their length."""
    bad_counter_frames: int = 0
    """Frames rejected for their message counter."""
    bad_checksum_frames: int = 0
    """Frames rejected for their checksum."""


@dataclass(frozen=True, slots=True)
class SupervisorInputs:
    """Everything the loop knows at ``now_s``: decoded values and bus and process health."""

    now_s: float
    """Time of this call, seconds on the loop's monotonic clock. Must not go backwards."""
    driver_demand_pct: Reading
    """EEC1 SPN 512 Driver's Demand Engine % Torque: the pass-through quantity."""
    actual_torque_pct: Reading
    """EEC1 SPN 513 Actual Engine % Torque (critical: the engine's own report)."""
    engine_speed_rpm: Reading
    """EEC1 SPN 190 Engine Speed."""
    vehicle_speed_kph: Reading
    """CCVS1 SPN 84 Wheel-Based Vehicle Speed, km/h."""
    accel_pedal_pct: Reading
    """EEC2 SPN 91 Accelerator Pedal Position 1."""
    brake_pedal_pct: Reading
    """EBC1 SPN 521 Brake Pedal Position."""
    brake_switch: Reading
    """CCVS1 SPN 597 Brake Switch: 1.0 = depressed."""
    current_gear: Reading
    """ETC2 SPN 523 Transmission Current Gear (0 neutral, negative reverse)."""
    shift_in_process: Reading
    """ETC1 SPN 574 Transmission Shift In Process: 1.0 = shifting."""
    output_shaft_speed_rpm: Reading
    """ETC1 SPN 191 Transmission Output Shaft Speed."""
    eco_enable: bool
    """Driver's eco-assist switch (EcoSwitches). Pass False when its frame is stale/invalid."""
    model_verified: bool
    """Policy file passed manifest, checker and self-test (Part B row 7)."""
    max_available_pct: Reading | None = None
    """EEC2 SPN 3357 Actual Maximum Available Engine % Torque; an upper bound when valid."""
    clutch_switch: Reading | None = None
    """CCVS1 SPN 598 Clutch Switch (1.0 = depressed), if the loop decodes it."""
    kickdown_switch: Reading | None = None
    """EEC2 SPN 559 Kickdown Switch (1.0 = active), if the loop decodes it."""
    abs_asr_active: Reading | None = None
    """EBC1 SPN 561-563 any of ASR engine/brake control or ABS active (1.0), if decoded."""
    frame_health: Mapping[Pgn, FrameHealth] = field(default_factory=dict)
    """Cumulative frame counts per PGN; a PGN missing here has not changed."""
    send_failed: bool = False
    """A send of ours failed since the previous call (python-can ``CanError``/timeout)."""
    bus_lost: bool = False
    """The bus is gone (bus-off, transport closed, no frame at all for 100 ms)."""
    foreign_sa_frame: bool = False
    """A frame with our source address that we did not send was received (Part B row 9)."""
    loop_overrun: bool = False
    """The loop missed its deadline (cycle too long twice, RX queue too deep)."""
    release_requested: bool = False
    """The loop wants to stop (shutdown, policy asks to exit): soft hand-back, no re-entry."""


@dataclass(frozen=True, slots=True)
class PolicyProposal:
    """What the policy asks for. Untrusted: any value, including NaN and inf, is allowed here."""

    engine_torque_pct: float
    """Engine torque request, % of the reference torque. See :func:`torque_nm_to_pct`."""
    brake_accel_mps2: float
    """External deceleration demand, m/s^2, <= 0 (0 = no brake)."""
    gear_cmd: float
    """Paper's u_g: -1 downshift, 0 stay, +1 upshift. Anything else is invalid."""
    seq: int
    """Sequence number; each new number is a new proposal (violations count once each)."""
    timestamp_s: float
    """When the policy produced it, on the same clock as ``SupervisorInputs.now_s``."""


def torque_nm_to_pct(torque_nm: float, reference_torque_nm: float) -> float:
    """Engine torque in N*m -> % of the reference torque (EC1 SPN 544); NaN if unknown.

    A NaN result makes the proposal invalid, so a missing reference torque can never turn into
    a torque request.
    """
    try:
        ref = float(reference_torque_nm)
        tq = float(torque_nm)
    except (TypeError, ValueError):
        return math.nan
    if not (math.isfinite(ref) and ref > 0):
        return math.nan
    return 100.0 * tq / ref


# --- outputs and state ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Command:
    """What the loop may send, in physical units; the loop encodes it into TSC1, TC1 and XBR.

    Hand-back: ``override_mode`` DISABLED with ``engine_torque_pct`` None (sent as 0xFF, not
    available), ``gear_request`` TAKE_NO_ACTION, ``brake_accel_mps2`` None (XBR inactive).
    """

    mode: Mode
    """Supervisor mode after this call (EcoStatus.EcoMode)."""
    override_mode: OverrideMode
    """TSC1 SPN 695: DISABLED or TORQUE_CONTROL (docs/safety.md explains why not LIMIT)."""
    engine_torque_pct: float | None
    """TSC1 SPN 518 + 4191, a multiple of 0.125 %; None when override is disabled."""
    brake_accel_mps2: float | None
    """XBR SPN 2920 external acceleration demand (< 0, multiple of 1/2048); None = inactive."""
    gear_request: GearRequest
    """TC1 SPN 525."""
    exit_requested: bool = False
    """Bus lost or sends failing: send hand-back frames while possible, flush logs, exit != 0."""
    causes: Cause = Cause.NONE
    """Conditions behind this command (EcoStatus.EcoFaultFlags)."""

    @property
    def is_handback(self) -> bool:
        """True for the hand-back command (driver in control)."""
        return (
            self.override_mode is OverrideMode.DISABLED
            and self.engine_torque_pct is None
            and self.brake_accel_mps2 is None
            and self.gear_request is GearRequest.TAKE_NO_ACTION
        )

    @property
    def reason_code(self) -> int:
        """0 if no cause, else 1 + index of the lowest cause bit (EcoStatus.EcoLastReason)."""
        c = int(self.causes)
        return 0 if c == 0 else (c & -c).bit_length()


def handback_command(mode: Mode, causes: Cause = Cause.NONE, exit_requested: bool = False):
    """The R-hard command: override disabled, take no action, XBR inactive."""
    return Command(
        mode=mode,
        override_mode=OverrideMode.DISABLED,
        engine_torque_pct=None,
        brake_accel_mps2=None,
        gear_request=GearRequest.TAKE_NO_ACTION,
        exit_requested=exit_requested,
        causes=causes,
    )


@dataclass(frozen=True, slots=True)
class HeldValue:
    """Last good sample of a signal: value and receive time (``now_s - age_s``)."""

    value: float
    sample_s: float


@dataclass(frozen=True, slots=True)
class PendingShift:
    """A shift request being repeated until the TCM acknowledges it."""

    direction: int
    from_gear: int
    requested_s: float


@dataclass(frozen=True, slots=True)
class SupervisorStats:
    """Counts for the run summary (nothing is silently dropped)."""

    steps: int = 0
    hard_handbacks: int = 0
    soft_handbacks: int = 0
    activations: int = 0
    held_samples: int = 0
    policy_violations: int = 0
    torque_clamps: int = 0
    shift_requests: int = 0
    shifts_blocked: int = 0
    shift_ack_timeouts: int = 0


@dataclass(frozen=True, slots=True)
class SupervisorState:
    """Everything the supervisor remembers between calls. Create with :func:`initial_state`."""

    mode: Mode = Mode.PASSIVE
    """Current mode."""
    mode_since_s: float | None = None
    """When the current mode was entered."""
    now_s: float | None = None
    """Time of the last valid call (None before the first)."""
    enable_prev: bool = False
    """Eco-enable switch at the previous call, for edge detection."""
    healthy_since_s: float | None = None
    """Start of the current healthy period outside ACTIVE (None = not healthy)."""
    model_was_verified: bool = False
    """The model has been verified at some point (losing it then latches FAULT)."""
    releasing_since_s: float | None = None
    """Start of a soft hand-back in progress (None = none)."""
    fault_causes: Cause = Cause.NONE
    """Why FAULT latched."""
    fault_reason: str = ""
    """Text of the latching condition."""
    exit_requested: bool = False
    """Latched: the loop must exit (bus lost or sends failing)."""
    held: tuple[HeldValue | None, ...] = ()
    """Last good sample per signal, in the supervisor's signal order."""
    frame_counts: tuple[FrameHealth | None, ...] = ()
    """Cumulative frame counts seen last, per ``Pgn`` (order of the enum)."""
    counter_strikes: tuple[int, ...] = ()
    """panda-style counter/checksum strikes per ``Pgn``."""
    dlc_consecutive: tuple[int, ...] = ()
    """Consecutive wrong-length frames per ``Pgn``."""
    send_fail_streak: int = 0
    """Consecutive calls with a failed send."""
    torque_offset_pct: float = 0.0
    """Rate-limited request - driver's demand, before rounding to the TSC1 grid."""
    rt_ref_offset_pct: float = 0.0
    """Offset at the start of the current real-time window."""
    rt_ref_s: float | None = None
    """Start of the current real-time window."""
    brake_accel_mps2: float = 0.0
    """Last brake demand (0 = inactive)."""
    pending_shift: PendingShift | None = None
    """Shift request not yet acknowledged by the TCM."""
    last_shift_request_s: float | None = None
    """Time of our last shift request (dwell)."""
    last_gear: int | None = None
    """Last fresh, valid current gear."""
    last_gear_change_s: float | None = None
    """When the current gear last changed (dwell, whoever shifted)."""
    last_policy_seq: int | None = None
    """``seq`` of the last proposal judged."""
    policy_bad_streak: int = 0
    """Consecutive invalid proposals."""
    policy_bad_times_s: tuple[float, ...] = ()
    """Times of invalid proposals within the last ``policy_bad_window_s``."""
    stats: SupervisorStats = SupervisorStats()
    """Counts for the run summary."""


# --- signal table -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _SignalSpec:
    name: str
    pgn: Pgn
    kind: str  # "float", "bool", "gear"
    critical: bool


_SIGNALS: tuple[_SignalSpec, ...] = (
    _SignalSpec("driver_demand_pct", Pgn.EEC1, "float", True),
    _SignalSpec("actual_torque_pct", Pgn.EEC1, "float", True),
    _SignalSpec("engine_speed_rpm", Pgn.EEC1, "float", True),
    _SignalSpec("vehicle_speed_kph", Pgn.CCVS1, "float", True),
    _SignalSpec("accel_pedal_pct", Pgn.EEC2, "float", True),
    _SignalSpec("brake_pedal_pct", Pgn.EBC1, "float", True),
    _SignalSpec("brake_switch", Pgn.CCVS1, "bool", True),
    _SignalSpec("current_gear", Pgn.ETC2, "gear", True),
    _SignalSpec("shift_in_process", Pgn.ETC1, "bool", True),
    _SignalSpec("output_shaft_speed_rpm", Pgn.ETC1, "float", True),
    _SignalSpec("max_available_pct", Pgn.EEC2, "float", False),
    _SignalSpec("clutch_switch", Pgn.CCVS1, "bool", True),
    _SignalSpec("kickdown_switch", Pgn.EEC2, "bool", True),
    _SignalSpec("abs_asr_active", Pgn.EBC1, "bool", True),
)
_SIGNAL_INDEX = {s.name: i for i, s in enumerate(_SIGNALS)}
_PGNS: tuple[Pgn, ...] = tuple(Pgn)

#: Signals a shift request (or HOLD) must have fresh and valid: never shift from stale data.
_SHIFT_SIGNALS = ("current_gear", "shift_in_process", "output_shaft_speed_rpm")


def initial_state() -> SupervisorState:
    """State at start-up (and after a restart, the only way to clear FAULT)."""
    return SupervisorState(
        held=(None,) * len(_SIGNALS),
        frame_counts=(None,) * len(_PGNS),
        counter_strikes=(0,) * len(_PGNS),
        dlc_consecutive=(0,) * len(_PGNS),
    )


def _finite(x: object) -> bool:
    try:
        return math.isfinite(x)  # type: ignore[arg-type]
    except TypeError:
        return False


def _plausible(spec: _SignalSpec, v: float, limits: Limits) -> bool:
    """Range check of a value the loop marked VALID (defence in depth, Part B row 2)."""
    if not _finite(v):
        return False
    if spec.kind == "bool":
        return v in (0.0, 1.0)
    if spec.kind == "gear":
        return v == int(v) and limits.gear_plausible_min <= v <= limits.n_gears
    n = spec.name
    if n in ("driver_demand_pct", "actual_torque_pct"):
        return TORQUE_RANGE_PCT[0] <= v <= TORQUE_RANGE_PCT[1]
    if n in ("accel_pedal_pct", "brake_pedal_pct", "max_available_pct"):
        return 0.0 <= v <= 100.0
    if n == "engine_speed_rpm":
        return 0.0 <= v <= limits.engine_speed_plausible_max_rpm
    if n == "vehicle_speed_kph":
        return 0.0 <= v <= limits.vehicle_speed_plausible_max_kph
    if n == "output_shaft_speed_rpm":
        return 0.0 <= v <= limits.engine_speed_plausible_max_rpm / limits.gear_ratios[-1]
    raise AssertionError(n)  # pragma: no cover - every signal is listed above


def _age_ok(reading: Reading, spec: _SignalSpec, limits: Limits) -> bool:
    a = reading.age_s
    return _finite(a) and 0.0 <= a <= limits._stale_by_pgn[spec.pgn]


def _raw_values(inputs: SupervisorInputs, limits: Limits) -> dict[str, float | None]:
    """Values that are fresh, VALID and in range right now; None otherwise. Stateless."""
    out: dict[str, float | None] = {}
    for spec in _SIGNALS:
        r = getattr(inputs, spec.name)
        ok = (
            r is not None
            and r.status is SignalStatus.VALID
            and _age_ok(r, spec, limits)
            and _plausible(spec, r.value, limits)
        )
        out[spec.name] = float(r.value) if ok else None
    return out


def _stale_causes(inputs: SupervisorInputs, limits: Limits) -> list[tuple[Cause, str]]:
    out = []
    for spec in _SIGNALS:
        r = getattr(inputs, spec.name)
        if r is None or not spec.critical or _age_ok(r, spec, limits):
            continue
        out.append(
            (
                Cause.STALE_INPUT,
                f"stale {spec.pgn.name} {spec.name} (age {r.age_s!r} s > "
                f"{limits.stale_after_s(spec.pgn):.3f} s)",
            )
        )
    return out


def _driver_braking(values: Mapping[str, float | None], limits: Limits) -> bool:
    sw = values.get("brake_switch")
    pedal = values.get("brake_pedal_pct")
    return sw == 1.0 or (pedal is not None and pedal > limits.brake_pedal_pressed_pct)


def _shaft_speed_kph(shaft_rpm: float, limits: Limits) -> float:
    wheel_rad_s = shaft_rpm * 2.0 * math.pi / 60.0 / limits.final_drive_ratio
    return wheel_rad_s * limits.wheel_radius_m * 3.6


def _value_causes(values: Mapping[str, float | None], limits: Limits) -> list[tuple[Cause, str]]:
    """Driver overrides, operating window and speed cross-check on the given values."""
    out = []
    if limits.brake_hands_back and _driver_braking(values, limits):
        out.append((Cause.DRIVER_OVERRIDE, "driver brakes"))
    for name, what in (
        ("clutch_switch", "clutch depressed"),
        ("kickdown_switch", "kickdown"),
        ("abs_asr_active", "ABS/ASR active"),
    ):
        if values.get(name) == 1.0:
            out.append((Cause.DRIVER_OVERRIDE, what))
    v = values.get("vehicle_speed_kph")
    if v is not None and not (limits.active_speed_min_kph <= v <= limits.active_speed_max_kph):
        out.append(
            (
                Cause.SPEED_WINDOW,
                f"speed {v:.1f} km/h outside [{limits.active_speed_min_kph:g}, "
                f"{limits.active_speed_max_kph:g}]",
            )
        )
    shaft = values.get("output_shaft_speed_rpm")
    if v is not None and shaft is not None:
        diff_mps = abs(v - _shaft_speed_kph(shaft, limits)) / 3.6
        if diff_mps > limits.speed_mismatch_max_mps:
            out.append(
                (
                    Cause.SPEED_MISMATCH,
                    f"wheel speed and output shaft speed differ by {diff_mps:.2f} m/s "
                    f"> {limits.speed_mismatch_max_mps:g}",
                )
            )
    return out


def _stateless_causes(
    inputs: SupervisorInputs, limits: Limits, raw: Mapping[str, float | None] | None = None
) -> list[tuple[Cause, str]]:
    """Hand-back conditions visible from the inputs alone (shared with the envelope check)."""
    out = _stale_causes(inputs, limits)
    if inputs.bus_lost:
        out.append((Cause.BUS_LOSS, "bus lost"))
    if inputs.loop_overrun:
        out.append((Cause.LOOP_OVERRUN, "control loop overrun"))
    if inputs.foreign_sa_frame:
        out.append((Cause.ADDRESS_CONFLICT, "frame with our source address that we did not send"))
    if not inputs.model_verified:
        out.append((Cause.MODEL_NOT_VERIFIED, "policy model not verified"))
    out.extend(_value_causes(_raw_values(inputs, limits) if raw is None else raw, limits))
    return out


# --- shift interlocks --------------------------------------------------------------------------


def predicted_engine_speed_rpm(output_shaft_rpm: float, gear: int, limits: Limits) -> float:
    """Engine speed in forward ``gear`` (1-based) at this output shaft speed, clutch closed."""
    return output_shaft_rpm * limits.gear_ratios[gear - 1]


def shift_block_reason(
    direction: int,
    current_gear: float | None,
    shift_in_process: bool | None,
    output_shaft_rpm: float | None,
    since_last_shift_s: float | None,
    limits: Limits,
) -> str | None:
    """Why a one-gear shift must not be requested now, or None if it may.

    Interlocks (Part B row 6): one gear at a time, forward gears only, fresh data, no shift
    while one is in process, ``shift_dwell_s`` since the last request or gear change
    (``since_last_shift_s`` None = never), predicted engine speed inside
    [idle + margin, max - margin] in the direction the shift moves it (a downshift is checked
    against the maximum, an upshift against idle).
    """
    if direction not in (-1, 1):
        return f"shift direction {direction!r} is not -1 or +1"
    if current_gear is None or shift_in_process is None or output_shaft_rpm is None:
        return "gear, shift state or output shaft speed not fresh and valid"
    if shift_in_process:
        return "shift in process"
    if current_gear != int(current_gear) or not 1 <= current_gear <= limits.n_gears:
        return f"current gear {current_gear!r} is not a forward gear"
    target = int(current_gear) + direction
    if not 1 <= target <= limits.n_gears:
        return f"no gear {target}"
    if since_last_shift_s is not None and since_last_shift_s < limits.shift_dwell_s:
        return f"dwell: {since_last_shift_s:.2f} s < {limits.shift_dwell_s:g} s since last shift"
    rpm = predicted_engine_speed_rpm(output_shaft_rpm, target, limits)
    lo = limits.idle_speed_rpm + limits.shift_rpm_margin_rpm
    hi = limits.max_engine_speed_rpm - limits.shift_rpm_margin_rpm
    # A downshift raises the engine speed (risk: overspeed), an upshift lowers it (risk:
    # lugging below idle). Below idle a downshift is harmless: the clutch slips or opens, as
    # the vehicle's own rule (controller.drivetrain.shift_feasibility) allows.
    if (direction < 0 and rpm > hi) or (direction > 0 and rpm < lo):
        return f"engine speed in gear {target} would be {rpm:.0f} rpm, outside [{lo:g}, {hi:g}]"
    return None


# --- envelope -----------------------------------------------------------------------------------


def _quantize_down(x: float, res: float) -> float:
    return math.floor(x / res + _EPS) * res


def _torque_on_grid(driver_pct: float, offset_pct: float, hi_pct: float) -> float:
    """The request on the 0.125 % grid, rounded towards the driver's demand.

    The rate-limited offset is kept unrounded in the state; rounding only the command towards
    the driver means rounding can never add authority or speed up a ramp away from the driver.
    """
    res = TORQUE_RESOLUTION_PCT
    x = driver_pct + offset_pct
    q = _quantize_down(x, res) if offset_pct >= 0 else math.ceil(x / res - _EPS) * res
    if q > hi_pct + _EPS:
        q = _quantize_down(hi_pct, res)
    return q


def _quantize_brake(b: float) -> float:
    """Towards zero (less braking) on the XBR grid; 0.0 means inactive."""
    q = math.ceil(b / XBR_RESOLUTION_MPS2 - _EPS) * XBR_RESOLUTION_MPS2
    return 0.0 if q > -XBR_RESOLUTION_MPS2 / 2 else q


def _torque_band(
    driver_pct: float,
    max_available_pct: float | None,
    braking_driver: bool,
    xbr_active: bool,
    limits: Limits,
) -> tuple[float, float]:
    """[lo, hi] for the torque request, % (authority around the driver, absolute clamp)."""
    upper_abs = limits.torque_max_pct
    if max_available_pct is not None:
        upper_abs = min(upper_abs, max_available_pct)
    up = 0.0 if braking_driver else limits.authority_up_pct
    lo = max(limits.torque_min_pct, driver_pct - limits.authority_down_pct)
    hi = min(upper_abs, driver_pct + up)
    if xbr_active:
        hi = min(hi, max(lo, driver_pct))  # never add torque while braking
    return min(lo, hi), hi


def envelope_violations(
    command: Command, inputs: SupervisorInputs, limits: Limits
) -> tuple[str, ...]:
    """What is wrong with ``command`` given ``inputs`` (empty = inside the envelope). Pure.

    Checks what can be checked without history: the hand-back is always allowed; anything else
    must be ACTIVE torque control with no hand-back condition present, torque on the TSC1 grid
    inside the authority band (when the driver's demand is valid), XBR inside its limits and
    only with the accelerator released, shifts only one forward gear with fresh data, no shift
    in process and the predicted engine speed inside the window. Rate limits, dwell and hold
    rules need the state and are tested on :func:`step` directly.
    """
    if command.is_handback:
        return ()
    out = []
    if command.mode is not Mode.ACTIVE:
        out.append(f"non-hand-back command in mode {command.mode.name}")
    if command.override_mode is not OverrideMode.TORQUE_CONTROL:
        out.append(f"override mode {command.override_mode!r} is not TORQUE_CONTROL")
    raw = _raw_values(inputs, limits)
    for _, msg in _stateless_causes(inputs, limits, raw):
        out.append(f"hand-back required: {msg}")
    braking_driver = not limits.brake_hands_back and _driver_braking(raw, limits)
    b = command.brake_accel_mps2
    if b is not None:
        if not (_finite(b) and limits.brake_min_accel_mps2 - _EPS <= b < 0):
            out.append(f"brake demand {b!r} outside [{limits.brake_min_accel_mps2}, 0)")
        elif abs(b / XBR_RESOLUTION_MPS2 - round(b / XBR_RESOLUTION_MPS2)) > 1e-6:
            out.append(f"brake demand {b!r} not on the XBR grid")
        pedal = raw["accel_pedal_pct"]
        if pedal is not None and pedal > limits.xbr_max_accel_pedal_pct:
            out.append(f"brake demand with accelerator at {pedal:g} %")
        if braking_driver:
            out.append("brake demand while the driver brakes")
    t = command.engine_torque_pct
    if t is None or not _finite(t):
        out.append(f"torque request {t!r} is not a number")
    else:
        if abs(t / TORQUE_RESOLUTION_PCT - round(t / TORQUE_RESOLUTION_PCT)) > 1e-6:
            out.append(f"torque request {t!r} not on the {TORQUE_RESOLUTION_PCT} % grid")
        if not limits.torque_min_pct - _EPS <= t <= limits.torque_max_pct + _EPS:
            out.append(
                f"torque request {t:g} % outside [{limits.torque_min_pct:g}, "
                f"{limits.torque_max_pct:g}]"
            )
        ma = raw["max_available_pct"]
        if ma is not None and t > ma + _EPS:
            out.append(f"torque request {t:g} % above max available {ma:g} %")
        d = raw["driver_demand_pct"]
        if d is not None:
            lo, hi = _torque_band(d, ma, braking_driver, b is not None, limits)
            lo = _quantize_down(lo, TORQUE_RESOLUTION_PCT)
            if not lo - _EPS <= t <= hi + _EPS:
                out.append(f"torque request {t:g} % outside band [{lo:g}, {hi:g}] (driver {d:g})")
    g = command.gear_request
    if not isinstance(g, GearRequest):
        out.append(f"gear request {g!r} is not a GearRequest")
    elif g is not GearRequest.TAKE_NO_ACTION:
        if any(raw[n] is None for n in _SHIFT_SIGNALS):
            out.append(f"{g.name} without fresh, valid gear data")
        elif g is not GearRequest.HOLD:
            direction = 1 if g is GearRequest.UPSHIFT_1 else -1
            sip = raw["shift_in_process"]
            why = shift_block_reason(
                direction,
                raw["current_gear"],
                None if sip is None else sip == 1.0,
                raw["output_shaft_speed_rpm"],
                None,
                limits,
            )
            if why:
                out.append(f"{g.name} not allowed: {why}")
    return tuple(out)


def command_in_envelope(command: Command, inputs: SupervisorInputs, limits: Limits) -> bool:
    """True if ``command`` may be sent given ``inputs`` (see :func:`envelope_violations`)."""
    return not envelope_violations(command, inputs, limits)


# --- step helpers -------------------------------------------------------------------------------


def _rate_limit(prev: float, target: float, away: float, toward: float) -> float:
    """Move ``prev`` towards ``target``: |x| grows by at most ``away``, shrinks by ``toward``.

    Crossing zero stops at zero for this step, so a sign change never uses the fast rate for
    the part that moves away from zero.
    """
    if target == prev:
        return prev
    if prev >= 0 and target > prev:
        return min(target, prev + away)
    if prev <= 0 and target < prev:
        return max(target, prev - away)
    if prev > 0:  # shrinking from above
        return max(target, prev - toward) if target >= 0 else max(0.0, prev - toward)
    return min(target, prev + toward) if target <= 0 else min(0.0, prev + toward)


def _proposal_problem(p: PolicyProposal) -> str | None:
    try:
        tq = float(p.engine_torque_pct)
        br = float(p.brake_accel_mps2)
        g = float(p.gear_cmd)
    except (TypeError, ValueError):
        return "non-numeric policy output"
    if not math.isfinite(tq):
        return f"engine torque {tq!r}"
    if not TORQUE_RANGE_PCT[0] <= tq <= TORQUE_RANGE_PCT[1]:
        return f"engine torque {tq:g} % outside the J1939 range"
    if not math.isfinite(br):
        return f"brake demand {br!r}"
    if not XBR_MIN_MPS2 <= br <= 0.0:
        return f"brake demand {br:g} m/s^2 outside [{XBR_MIN_MPS2}, 0]"
    if g not in (-1.0, 0.0, 1.0):
        return f"gear command {g!r} not in {{-1, 0, 1}}"
    return None


@dataclass(frozen=True, slots=True)
class _Active:
    command: Command
    torque_offset_pct: float
    rt_ref_offset_pct: float
    rt_ref_s: float | None
    brake_accel_mps2: float
    pending_shift: PendingShift | None
    last_shift_request_s: float | None
    notes: tuple[str, ...]
    clamped: bool
    shift_requested: bool
    shift_blocked: bool
    shift_timeout: bool
    released: bool  # offset at the point closest to the driver's demand, no brake demand


def _active_command(
    state: SupervisorState,
    eff: Mapping[str, float | None],
    raw: Mapping[str, float | None],
    proposal: PolicyProposal | None,
    releasing: bool,
    entering: bool,
    now: float,
    dt: float,
    causes: Cause,
    limits: Limits,
) -> _Active:
    """The ACTIVE command. ``proposal`` is None when the policy output is invalid this step."""
    notes: list[str] = []
    safe_now = proposal is None and not releasing  # replace by the safe value immediately
    prev_off = 0.0 if entering else state.torque_offset_pct
    prev_b = 0.0 if entering else state.brake_accel_mps2
    rt_ref = 0.0 if entering else state.rt_ref_offset_pct
    rt_ref_s = now if entering else state.rt_ref_s
    pending = None if entering else state.pending_shift
    last_req = state.last_shift_request_s

    driver = eff["driver_demand_pct"]
    assert driver is not None  # a missing driver demand is a hand-back cause
    braking_driver = not limits.brake_hands_back and (
        _driver_braking(eff, limits) or _driver_braking(raw, limits)
    )
    pedal = eff["accel_pedal_pct"]
    pedal_raw = raw["accel_pedal_pct"]
    pedal_pressed = any(
        x is not None and x > limits.xbr_max_accel_pedal_pct for x in (pedal, pedal_raw)
    )

    # brake demand (XBR)
    if safe_now or braking_driver or pedal_pressed:
        b = 0.0
    elif releasing:
        b = min(0.0, prev_b + limits.brake_release_jerk_mps3 * dt)
    else:
        target_b = min(0.0, max(limits.brake_min_accel_mps2, float(proposal.brake_accel_mps2)))
        if target_b < prev_b:
            b = max(target_b, prev_b - limits.brake_apply_jerk_mps3 * dt)
        else:
            b = min(target_b, prev_b + limits.brake_release_jerk_mps3 * dt)
    b = _quantize_brake(b)

    # torque request (TSC1 torque control), as an offset from the driver's demand
    lo, hi = _torque_band(driver, raw["max_available_pct"], braking_driver, b < 0, limits)
    off_lo, off_hi = lo - driver, hi - driver
    target = 0.0 if (safe_now or releasing) else float(proposal.engine_torque_pct) - driver
    target_c = min(off_hi, max(off_lo, target))
    clamped = not (safe_now or releasing) and abs(target_c - target) > _EPS
    if clamped:
        notes.append(f"torque {driver + target:g} % clamped to [{lo:g}, {hi:g}]")
    if safe_now:
        off = target_c
    else:
        off = _rate_limit(
            prev_off,
            target_c,
            limits.rate_away_pct_per_s * dt,
            limits.rate_toward_pct_per_s * dt,
        )
        off = min(max(rt_ref + limits.rt_max_delta_pct, 0.0), off)
        off = max(min(rt_ref - limits.rt_max_delta_pct, 0.0), off)
    off = min(off_hi, max(off_lo, off))  # absolute and authority bounds win over rates
    torque = _torque_on_grid(driver, off, hi)
    if rt_ref_s is None or now - rt_ref_s >= limits.rt_window_s:
        rt_ref, rt_ref_s = off, now

    # gear request (TC1)
    shift_requested = shift_blocked = shift_timeout = False
    gear, sip, shaft = (raw[n] for n in _SHIFT_SIGNALS)
    if safe_now:
        req, pending = GearRequest.TAKE_NO_ACTION, None
    elif gear is None or sip is None or shaft is None:
        req, pending = GearRequest.TAKE_NO_ACTION, None
        notes.append("gear data not fresh: take no action")
    elif sip == 1.0:
        req, pending = GearRequest.TAKE_NO_ACTION, None  # let the TCM finish its shift
    elif releasing:
        req, pending = GearRequest.HOLD, None
    else:
        g = int(gear)
        req = None
        if pending is not None:
            if g != pending.from_gear:
                req, pending = GearRequest.HOLD, None  # acknowledged: the gear changed
            elif now - pending.requested_s > limits.shift_ack_timeout_s:
                req, pending, shift_timeout = GearRequest.HOLD, None, True
                notes.append("shift request not acknowledged: dropped")
            else:
                why = shift_block_reason(pending.direction, gear, False, shaft, None, limits)
                if why:
                    req, pending = GearRequest.HOLD, None
                    notes.append(f"shift request withdrawn: {why}")
                else:
                    req = _SHIFT_REQUEST[pending.direction]
        if req is None:
            u = int(float(proposal.gear_cmd))
            if u == 0:
                req = GearRequest.HOLD
            else:
                since_refs = [
                    x
                    for x in (state.last_shift_request_s, state.last_gear_change_s)
                    if x is not None
                ]
                since = now - max(since_refs) if since_refs else None
                why = shift_block_reason(u, gear, False, shaft, since, limits)
                if why:
                    req, shift_blocked = GearRequest.HOLD, True
                    notes.append(f"shift blocked: {why}")
                else:
                    req = _SHIFT_REQUEST[u]
                    pending = PendingShift(u, g, now)
                    last_req = now
                    shift_requested = True

    cmd = Command(
        mode=Mode.ACTIVE,
        override_mode=OverrideMode.TORQUE_CONTROL,
        engine_torque_pct=torque,
        brake_accel_mps2=b if b < 0 else None,
        gear_request=req,
        causes=causes,
    )
    return _Active(
        cmd,
        off,
        rt_ref,
        rt_ref_s,
        b,
        pending,
        last_req,
        tuple(notes),
        clamped,
        shift_requested,
        shift_blocked,
        shift_timeout,
        abs(off - min(off_hi, max(off_lo, 0.0))) < _EPS and b == 0.0,
    )


_SHIFT_REQUEST = {1: GearRequest.UPSHIFT_1, -1: GearRequest.DOWNSHIFT_1}


def _flags(items: list[tuple[Cause, str]]) -> Cause:
    c = Cause.NONE
    for flag, _ in items:
        c |= flag
    return c


def _texts(items: list[tuple[Cause, str]]) -> str:
    seen: list[str] = []
    for _, msg in items:
        if msg not in seen:
            seen.append(msg)
    return "; ".join(seen)


# --- the state machine ---------------------------------------------------------------------------


def step(
    state: SupervisorState,
    inputs: SupervisorInputs,
    proposal: PolicyProposal | None,
    limits: Limits,
) -> tuple[SupervisorState, Command, str]:
    """One supervisor call: returns (new state, command to send, reason).

    ``proposal`` is the latest policy output (None if there is none). The same proposal may be
    passed to several calls (10 ms ticks between 100 ms policy steps); it is judged once per
    ``seq``. ``reason`` always describes the outcome; log it when the mode changes.
    """
    stats = state.stats
    now = inputs.now_s
    prev = state.now_s

    # -- clock: a time that is not finite or goes backwards is a loop bug: hand back.
    if not _finite(now) or (prev is not None and now < prev):
        # Nothing else is evaluated: ages are meaningless without a valid now. The time of the
        # state does not move, so the next valid call is judged against the last good time.
        fault_causes, fault_reason = state.fault_causes, state.fault_reason
        if inputs.foreign_sa_frame and state.mode is not Mode.FAULT:
            fault_causes = Cause.ADDRESS_CONFLICT
            fault_reason = "frame with our source address not sent by us"
        if fault_causes:
            mode = Mode.FAULT
        else:
            mode = Mode.FALLBACK if state.mode is Mode.ACTIVE else state.mode
        exit_req = state.exit_requested or inputs.bus_lost
        new = _replace(
            state,
            mode=mode,
            mode_since_s=state.mode_since_s if mode is state.mode else prev,
            healthy_since_s=None,
            releasing_since_s=None,
            fault_causes=fault_causes,
            fault_reason=fault_reason,
            exit_requested=exit_req,
            enable_prev=bool(inputs.eco_enable),
            torque_offset_pct=0.0,
            brake_accel_mps2=0.0,
            pending_shift=None,
            stats=_bump(stats, steps=1, hard_handbacks=int(state.mode is Mode.ACTIVE)),
        )
        reason = f"{mode.name}: clock fault (now_s {now!r} after {prev!r})"
        return new, handback_command(mode, Cause.CLOCK | fault_causes, exit_req), reason

    t = float(now)
    dt = 0.0 if prev is None else min(t - prev, limits.control_period_s)
    hard: list[tuple[Cause, str]] = []  # R-hard in ACTIVE, block entry otherwise
    blockers: list[tuple[Cause, str]] = []  # block entry only

    # -- inputs: freshness, validity, hold-last-good (Part B rows 1 and 2)
    held = list(state.held)
    eff: dict[str, float | None] = {}
    n_held = 0
    for i, spec in enumerate(_SIGNALS):
        r = getattr(inputs, spec.name)
        if r is None:
            eff[spec.name] = None
            continue
        if not _age_ok(r, spec, limits):
            eff[spec.name] = None  # stale: reported by _stateless_causes
            continue
        period = limits._period_by_pgn[spec.pgn]
        sample_s = t - r.age_s
        last = held[i]
        good = r.status is SignalStatus.VALID and _plausible(spec, r.value, limits)
        if good and spec.name == "vehicle_speed_kph" and last is not None:
            gap = max(sample_s - last.sample_s, period)
            good = abs(r.value - last.value) <= limits.vehicle_speed_max_rate_kph_per_s * gap
        if good:
            held[i] = HeldValue(float(r.value), sample_s)
            eff[spec.name] = float(r.value)
            continue
        window = limits.invalid_hold_periods * period
        if last is not None and sample_s - last.sample_s <= window and r.age_s <= window:
            eff[spec.name] = last.value
            n_held += 1
            if spec.critical:
                blockers.append(
                    (Cause.INVALID_INPUT, f"{spec.name} {r.status.name} (holding last good)")
                )
        else:
            eff[spec.name] = None
            if spec.critical:
                hard.append(
                    (
                        Cause.INVALID_INPUT,
                        f"{spec.pgn.name} {spec.name} not valid "
                        f"({getattr(r.status, 'name', r.status)}, value {r.value!r}) "
                        "for more than one period",
                    )
                )

    raw = _raw_values(inputs, limits)
    hard.extend(_stateless_causes(inputs, limits, raw))
    hard.extend(_value_causes(eff, limits))

    # -- frame integrity (Part B rows 3 and 4), from cumulative counts
    counts = list(state.frame_counts)
    strikes = list(state.counter_strikes)
    dlc = list(state.dlc_consecutive)
    for j, pgn in enumerate(_PGNS):
        fh = inputs.frame_health.get(pgn)
        if fh is None:
            continue
        old = counts[j] or FrameHealth()
        d_good = max(0, fh.good_frames - old.good_frames)
        d_dlc = max(0, fh.wrong_dlc_frames - old.wrong_dlc_frames)
        d_bad = max(0, fh.bad_counter_frames - old.bad_counter_frames) + max(
            0, fh.bad_checksum_frames - old.bad_checksum_frames
        )
        counts[j] = fh
        # Worst-case order inside one call: the bad frames first, then the good ones.
        peak = min(limits.counter_strikes_max, strikes[j] + d_bad)
        strikes[j] = max(0, peak - d_good)
        dlc[j] = d_dlc if d_good > 0 else min(dlc[j] + d_dlc, 1_000_000)
        if pgn not in CRITICAL_PGNS:
            continue
        if peak >= limits.counter_strikes_max:
            hard.append(
                (
                    Cause.FRAME_INTEGRITY,
                    f"{pgn.name} counter/checksum strikes reached {limits.counter_strikes_max}",
                )
            )
        elif strikes[j] > 0:
            blockers.append((Cause.FRAME_INTEGRITY, f"{pgn.name} strikes {strikes[j]}"))
        if dlc[j] >= limits.wrong_dlc_consecutive_max:
            hard.append(
                (Cause.FRAME_INTEGRITY, f"{pgn.name} {dlc[j]} consecutive frames of wrong length")
            )

    # -- sends and bus (Part B row 5)
    send_streak = state.send_fail_streak + 1 if inputs.send_failed else 0
    if send_streak >= limits.send_failures_max:
        hard.append((Cause.SEND_FAILURE, f"{send_streak} consecutive steps with failed sends"))
    elif send_streak:
        blockers.append((Cause.SEND_FAILURE, "a send failed"))
    exit_req = state.exit_requested or inputs.bus_lost or send_streak >= limits.send_failures_max
    if exit_req:
        blockers.append((Cause.BUS_LOSS if inputs.bus_lost else Cause.SEND_FAILURE, "exiting"))

    # -- policy output (Part B rows 6 and 10)
    good_proposal: PolicyProposal | None = None
    last_seq = state.last_policy_seq
    bad_streak = state.policy_bad_streak
    bad_times = tuple(x for x in state.policy_bad_times_s if t - x < limits.policy_bad_window_s)
    new_violation = False
    policy_note = ""
    if proposal is None:
        hard.append((Cause.POLICY_STALE, "no policy output"))
    else:
        age = t - proposal.timestamp_s if _finite(proposal.timestamp_s) else math.nan
        if not (_finite(age) and 0.0 <= age <= limits.policy_max_age_s):
            hard.append((Cause.POLICY_STALE, f"policy output age {age!r} s"))
        else:
            problem = _proposal_problem(proposal)
            is_new = proposal.seq != last_seq
            last_seq = proposal.seq
            if problem is None:
                good_proposal = proposal
                if is_new:
                    bad_streak = 0
            else:
                policy_note = f"policy output invalid ({problem}): safe value used"
                blockers.append((Cause.POLICY_INVALID, policy_note))
                if is_new:
                    new_violation = True
                    bad_streak += 1
                    bad_times = (*bad_times, t)

    # -- latched faults (Part B rows 6, 7 and 9)
    fault_items: list[tuple[Cause, str]] = []
    if inputs.foreign_sa_frame:
        fault_items.append((Cause.ADDRESS_CONFLICT, "frame with our source address not sent by us"))
    if state.model_was_verified and not inputs.model_verified:
        fault_items.append((Cause.MODEL_NOT_VERIFIED, "model verification lost"))
    if bad_streak >= limits.policy_bad_consecutive_max:
        fault_items.append((Cause.POLICY_FAULT, f"{bad_streak} consecutive invalid policy outputs"))
    elif len(bad_times) >= limits.policy_bad_window_max:
        fault_items.append(
            (
                Cause.POLICY_FAULT,
                f"{len(bad_times)} invalid policy outputs within {limits.policy_bad_window_s:g} s",
            )
        )

    stats = _bump(
        stats,
        steps=1,
        held_samples=n_held,
        policy_violations=int(new_violation),
    )

    # gear change tracking (for the dwell after any shift, ours or the TCM's)
    last_gear, last_gear_change_s = state.last_gear, state.last_gear_change_s
    if raw["current_gear"] is not None:
        g_now = int(raw["current_gear"])
        if last_gear is not None and g_now != last_gear:
            last_gear_change_s = t
        last_gear = g_now

    base = dict(
        now_s=t,
        enable_prev=bool(inputs.eco_enable),
        model_was_verified=state.model_was_verified or bool(inputs.model_verified),
        exit_requested=exit_req,
        held=tuple(held),
        frame_counts=tuple(counts),
        counter_strikes=tuple(strikes),
        dlc_consecutive=tuple(dlc),
        send_fail_streak=send_streak,
        last_policy_seq=last_seq,
        policy_bad_streak=bad_streak,
        policy_bad_times_s=bad_times,
        last_gear=last_gear,
        last_gear_change_s=last_gear_change_s,
    )
    passive_fields = dict(
        releasing_since_s=None,
        torque_offset_pct=0.0,
        rt_ref_offset_pct=0.0,
        rt_ref_s=None,
        brake_accel_mps2=0.0,
        pending_shift=None,
    )

    # -- FAULT: latched until restart
    if state.mode is Mode.FAULT or fault_items:
        was_active = state.mode is Mode.ACTIVE
        fault_causes = state.fault_causes | _flags(fault_items)
        fault_reason = state.fault_reason or _texts(fault_items)
        new = _replace(
            state,
            **base,
            **passive_fields,
            mode=Mode.FAULT,
            mode_since_s=state.mode_since_s if state.mode is Mode.FAULT else t,
            healthy_since_s=None,
            fault_causes=fault_causes,
            fault_reason=fault_reason,
            stats=_bump(stats, hard_handbacks=int(was_active)),
        )
        cmd = handback_command(Mode.FAULT, fault_causes | _flags(hard), exit_req)
        return new, cmd, f"FAULT (latched until restart): {fault_reason}"

    hard_flags = _flags(hard)

    # -- ACTIVE
    if state.mode is Mode.ACTIVE:
        if hard:
            new = _replace(
                state,
                **base,
                **passive_fields,
                mode=Mode.FALLBACK,
                mode_since_s=t,
                healthy_since_s=None,
                stats=_bump(stats, hard_handbacks=1),
            )
            cmd = handback_command(Mode.FALLBACK, hard_flags, exit_req)
            return new, cmd, f"FALLBACK (hard hand-back): {_texts(hard)}"
        releasing_since = state.releasing_since_s
        release_text = ""
        if not inputs.eco_enable or inputs.release_requested:
            release_text = "eco switched off" if not inputs.eco_enable else "release requested"
            if releasing_since is None:
                releasing_since = t
        releasing = releasing_since is not None
        causes = Cause.DRIVER_RELEASE if releasing else Cause.NONE
        if good_proposal is None:
            causes |= Cause.POLICY_INVALID
        if releasing and t - releasing_since >= limits.soft_handback_max_s:
            new = _replace(
                state,
                **base,
                **passive_fields,
                mode=Mode.PASSIVE,
                mode_since_s=t,
                healthy_since_s=None,
                stats=_bump(stats, soft_handbacks=1),
            )
            cmd = handback_command(Mode.PASSIVE, causes, exit_req)
            return new, cmd, "PASSIVE: soft hand-back timed out, override disabled"
        act = _active_command(
            state, eff, raw, good_proposal, releasing, False, t, dt, causes, limits
        )
        if releasing and act.released:
            new = _replace(
                state,
                **base,
                **passive_fields,
                mode=Mode.PASSIVE,
                mode_since_s=t,
                healthy_since_s=None,
                stats=_bump(stats, soft_handbacks=1),
            )
            cmd = handback_command(Mode.PASSIVE, causes, exit_req)
            return new, cmd, "PASSIVE: soft hand-back complete (torque back at driver's demand)"
        new = _replace(
            state,
            **base,
            mode=Mode.ACTIVE,
            mode_since_s=state.mode_since_s,
            healthy_since_s=None,
            releasing_since_s=releasing_since,
            torque_offset_pct=act.torque_offset_pct,
            rt_ref_offset_pct=act.rt_ref_offset_pct,
            rt_ref_s=act.rt_ref_s,
            brake_accel_mps2=act.brake_accel_mps2,
            pending_shift=act.pending_shift,
            last_shift_request_s=act.last_shift_request_s,
            stats=_bump(
                stats,
                torque_clamps=int(act.clamped),
                shift_requests=int(act.shift_requested),
                shifts_blocked=int(act.shift_blocked),
                shift_ack_timeouts=int(act.shift_timeout),
            ),
        )
        notes = list(act.notes)
        if policy_note:
            notes.insert(0, policy_note)
        if releasing:
            notes.insert(0, f"soft hand-back ({release_text or 'in progress'})")
        return new, act.command, "ACTIVE" + (": " + "; ".join(notes) if notes else "")

    # -- FALLBACK / PASSIVE
    problems = hard + blockers
    if inputs.release_requested:
        problems.append((Cause.DRIVER_RELEASE, "release requested"))
    healthy = not problems
    healthy_since = None
    if healthy:
        healthy_since = t if state.healthy_since_s is None else state.healthy_since_s
    mode = state.mode
    mode_since = state.mode_since_s
    if (
        mode is Mode.FALLBACK
        and mode_since is not None
        and t - mode_since >= limits.fallback_hold_s
    ):
        mode, mode_since = Mode.PASSIVE, t
    edge = bool(inputs.eco_enable) and not state.enable_prev
    healthy_for = 0.0 if healthy_since is None else t - healthy_since
    if (
        mode is Mode.PASSIVE
        and state.mode is Mode.PASSIVE
        and edge
        and healthy
        and healthy_for >= limits.entry_hold_s
    ):
        # dt = 0 on entry: the first ACTIVE command equals what the engine already gets.
        act = _active_command(
            state, eff, raw, good_proposal, False, True, t, 0.0, Cause.NONE, limits
        )
        new = _replace(
            state,
            **base,
            mode=Mode.ACTIVE,
            mode_since_s=t,
            healthy_since_s=None,
            releasing_since_s=None,
            torque_offset_pct=act.torque_offset_pct,
            rt_ref_offset_pct=act.rt_ref_offset_pct,
            rt_ref_s=act.rt_ref_s,
            brake_accel_mps2=act.brake_accel_mps2,
            pending_shift=act.pending_shift,
            last_shift_request_s=act.last_shift_request_s,
            stats=_bump(
                stats,
                activations=1,
                shift_requests=int(act.shift_requested),
                shifts_blocked=int(act.shift_blocked),
            ),
        )
        return (
            new,
            act.command,
            f"ACTIVE: entered on eco-enable edge after {healthy_for:.2f} s healthy",
        )
    new = _replace(
        state,
        **base,
        **passive_fields,
        mode=mode,
        mode_since_s=mode_since if mode_since is not None else t,
        healthy_since_s=healthy_since,
    )
    cmd = handback_command(mode, _flags(problems), exit_req)
    if problems:
        reason = f"{mode.name}: entry blocked: {_texts(problems)}"
    elif edge:
        reason = (
            f"{mode.name}: eco-enable edge ignored: healthy for {healthy_for:.2f} s "
            f"< {limits.entry_hold_s:g} s (release and press again)"
        )
    elif inputs.eco_enable:
        reason = f"{mode.name}: ready, eco enable already on: release and press again to engage"
    else:
        reason = f"{mode.name}: ready, waiting for eco enable"
    if mode is not state.mode and state.mode is Mode.FALLBACK:
        reason = f"{mode.name}: fallback over; " + reason.split(": ", 1)[1]
    return new, cmd, reason


_STATE_FIELDS = tuple(f.name for f in fields(SupervisorState))
_STATS_FIELDS = tuple(f.name for f in fields(SupervisorStats))


def _replace(state: SupervisorState, **changes) -> SupervisorState:
    values = {name: getattr(state, name) for name in _STATE_FIELDS}
    values.update(changes)
    return SupervisorState(**values)


def _bump(stats: SupervisorStats, **inc: int) -> SupervisorStats:
    if not any(inc.values()):
        return stats
    values = {name: getattr(stats, name) for name in _STATS_FIELDS}
    for k, v in inc.items():
        values[k] += v
    return SupervisorStats(**values)


__all__ = [
    "CRITICAL_PGNS",
    "TORQUE_RANGE_PCT",
    "TORQUE_RESOLUTION_PCT",
    "XBR_MIN_MPS2",
    "XBR_RESOLUTION_MPS2",
    "Cause",
    "Command",
    "FrameHealth",
    "GearRequest",
    "HeldValue",
    "Limits",
    "Mode",
    "OverrideMode",
    "PendingShift",
    "Pgn",
    "PolicyProposal",
    "Reading",
    "SignalStatus",
    "SupervisorInputs",
    "SupervisorState",
    "SupervisorStats",
    "command_in_envelope",
    "envelope_violations",
    "handback_command",
    "initial_state",
    "predicted_engine_speed_rpm",
    "shift_block_reason",
    "step",
    "torque_nm_to_pct",
]
