"""The supervisor's inputs, outputs and memory: frozen records, no behaviour beyond accessors.

* inputs: :class:`Reading`, :class:`FrameHealth`, :class:`SupervisorInputs` (what the loop
  decoded) and :class:`PolicyProposal` (what the policy asks for, untrusted);
* outputs: :class:`Command` and :func:`handback_command`;
* memory: :class:`SupervisorState` with :class:`HeldValue`, :class:`PendingShift` and
  :class:`SupervisorStats`; :func:`evolve` and :func:`bump_stats` build changed copies.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

from controller.supervisor.enums import Cause, GearRequest, Mode, OverrideMode, Pgn, SignalStatus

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


_STATE_FIELDS = tuple(f.name for f in fields(SupervisorState))
_STATS_FIELDS = tuple(f.name for f in fields(SupervisorStats))
#: All fields of a state / stats record as one tuple (one C call instead of a getattr each).
_state_values = operator.attrgetter(*_STATE_FIELDS)
_stats_values = operator.attrgetter(*_STATS_FIELDS)


def evolve(state: SupervisorState, **changes) -> SupervisorState:
    """A copy of ``state`` with ``changes`` (faster than ``dataclasses.replace`` with slots)."""
    values = dict(zip(_STATE_FIELDS, _state_values(state)))
    values.update(changes)
    return SupervisorState(**values)


def bump_stats(stats: SupervisorStats, **inc: int) -> SupervisorStats:
    """``stats`` with the given counters increased (the same object when nothing changes)."""
    if not any(inc.values()):
        return stats
    values = dict(zip(_STATS_FIELDS, _stats_values(stats)))
    for k, v in inc.items():
        values[k] += v
    return SupervisorStats(**values)
