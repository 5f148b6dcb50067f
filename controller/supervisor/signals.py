"""Signal checks: freshness, validity, plausibility, hold-last-good and the value conditions.

Part B rows 1 (stale input) and 2 (not available, error, implausible) and the entry / stay-active
conditions that are read off the values: driver overrides (brake, clutch, kickdown, ABS/ASR), the
speed window and the wheel vs output-shaft speed cross-check. Everything here is a pure function
of the inputs (and, for hold-last-good, of the held samples in the state).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping
from dataclasses import dataclass

from controller.supervisor.datatypes import HeldValue, Reading, SupervisorInputs
from controller.supervisor.enums import Cause, Pgn, SignalStatus
from controller.supervisor.limits import Limits

#: A finding: why the supervisor may not be (or stay) active, with the text for the reason.
Finding = tuple[Cause, str]


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One supervised signal: the ``SupervisorInputs`` field, its PGN, its kind and whether
    losing it hands back (``critical``)."""

    name: str
    pgn: Pgn
    kind: str  # "float", "bool", "gear"
    critical: bool


SIGNALS: tuple[SignalSpec, ...] = (
    SignalSpec("driver_demand_pct", Pgn.EEC1, "float", True),
    SignalSpec("actual_torque_pct", Pgn.EEC1, "float", True),
    SignalSpec("engine_speed_rpm", Pgn.EEC1, "float", True),
    SignalSpec("vehicle_speed_kph", Pgn.CCVS1, "float", True),
    SignalSpec("accel_pedal_pct", Pgn.EEC2, "float", True),
    SignalSpec("brake_pedal_pct", Pgn.EBC1, "float", True),
    SignalSpec("brake_switch", Pgn.CCVS1, "bool", True),
    SignalSpec("current_gear", Pgn.ETC2, "gear", True),
    SignalSpec("shift_in_process", Pgn.ETC1, "bool", True),
    SignalSpec("output_shaft_speed_rpm", Pgn.ETC1, "float", True),
    SignalSpec("max_available_pct", Pgn.EEC2, "float", False),
    SignalSpec("clutch_switch", Pgn.CCVS1, "bool", True),
    SignalSpec("kickdown_switch", Pgn.EEC2, "bool", True),
    SignalSpec("abs_asr_active", Pgn.EBC1, "bool", True),
)
SIGNAL_INDEX = {s.name: i for i, s in enumerate(SIGNALS)}
PGNS: tuple[Pgn, ...] = tuple(Pgn)

#: Signals a shift request (or HOLD) must have fresh and valid: never shift from stale data.
SHIFT_SIGNALS = ("current_gear", "shift_in_process", "output_shaft_speed_rpm")


def finite(x: object) -> bool:
    """True for a finite number; False for NaN, inf and anything that is not a number."""
    try:
        return math.isfinite(x)  # type: ignore[arg-type]
    except TypeError:
        return False


def plausible(spec: SignalSpec, v: float, limits: Limits) -> bool:
    """Range check of a value the loop marked VALID (defence in depth, Part B row 2).

    The float signals' ranges are derived once per :class:`Limits` (``_plausible_range``):
    this runs for every signal on every call.
    """
    if not finite(v):
        return False
    kind = spec.kind
    if kind == "float":
        rng = limits._plausible_range.get(spec.name)
        if rng is None:  # pragma: no cover - every float signal is listed
            raise AssertionError(spec.name)
        return rng[0] <= v <= rng[1]
    if kind == "bool":
        return v in (0.0, 1.0)
    return v == int(v) and limits.gear_plausible_min <= v <= limits.n_gears


def age_ok(reading: Reading, spec: SignalSpec, limits: Limits) -> bool:
    """Fresh: a finite, non-negative age within ``stale_factor`` periods of the PGN (row 1).

    One chained comparison does it (NaN and inf fail it, the limit is finite); anything that
    is not a number is not fresh.
    """
    try:
        return 0.0 <= reading.age_s <= limits._stale_by_pgn[spec.pgn]
    except (TypeError, ArithmeticError):
        return False


#: All supervised readings of an input in one call (``SIGNALS`` order).
signal_readings = operator.attrgetter(*(s.name for s in SIGNALS))


def raw_values(inputs: SupervisorInputs, limits: Limits) -> dict[str, float | None]:
    """Values that are fresh, VALID and in range right now; None otherwise. Stateless."""
    out: dict[str, float | None] = {}
    valid = SignalStatus.VALID
    for spec, r in zip(SIGNALS, signal_readings(inputs)):
        ok = (
            r is not None
            and r.status is valid
            and age_ok(r, spec, limits)
            and plausible(spec, r.value, limits)
        )
        out[spec.name] = float(r.value) if ok else None
    return out


def stale_causes(inputs: SupervisorInputs, limits: Limits) -> list[Finding]:
    """One finding per critical signal that is given but not fresh (row 1)."""
    out = []
    for spec, r in zip(SIGNALS, signal_readings(inputs)):
        if r is None or not spec.critical or age_ok(r, spec, limits):
            continue
        out.append(
            (
                Cause.STALE_INPUT,
                f"stale {spec.pgn.name} {spec.name} (age {r.age_s!r} s > "
                f"{limits.stale_after_s(spec.pgn):.3f} s)",
            )
        )
    return out


def driver_braking(values: Mapping[str, float | None], limits: Limits) -> bool:
    """The driver brakes: brake switch on or brake pedal above the pressed threshold."""
    sw = values.get("brake_switch")
    pedal = values.get("brake_pedal_pct")
    return sw == 1.0 or (pedal is not None and pedal > limits.brake_pedal_pressed_pct)


def shaft_speed_kph(shaft_rpm: float, limits: Limits) -> float:
    """Vehicle speed implied by the output shaft speed (final drive and wheel radius)."""
    wheel_rad_s = shaft_rpm * 2.0 * math.pi / 60.0 / limits.final_drive_ratio
    return wheel_rad_s * limits.wheel_radius_m * 3.6


def value_causes(values: Mapping[str, float | None], limits: Limits) -> list[Finding]:
    """Driver overrides, operating window and speed cross-check on the given values."""
    out = []
    if limits.brake_hands_back and driver_braking(values, limits):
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
        diff_mps = abs(v - shaft_speed_kph(shaft, limits)) / 3.6
        if diff_mps > limits.speed_mismatch_max_mps:
            out.append(
                (
                    Cause.SPEED_MISMATCH,
                    f"wheel speed and output shaft speed differ by {diff_mps:.2f} m/s "
                    f"> {limits.speed_mismatch_max_mps:g}",
                )
            )
    return out


def stateless_causes(
    inputs: SupervisorInputs, limits: Limits, raw: Mapping[str, float | None] | None = None
) -> list[Finding]:
    """Hand-back conditions visible from the inputs alone (shared with the envelope check)."""
    out = stale_causes(inputs, limits)
    if inputs.bus_lost:
        out.append((Cause.BUS_LOSS, "bus lost"))
    if inputs.loop_overrun:
        out.append((Cause.LOOP_OVERRUN, "control loop overrun"))
    if inputs.foreign_sa_frame:
        out.append((Cause.ADDRESS_CONFLICT, "frame with our source address that we did not send"))
    if not inputs.model_verified:
        out.append((Cause.MODEL_NOT_VERIFIED, "policy model not verified"))
    out.extend(value_causes(raw_values(inputs, limits) if raw is None else raw, limits))
    return out


@dataclass(frozen=True, slots=True)
class SignalCheck:
    """Outcome of :func:`check_signals` for one call."""

    effective: dict[str, float | None]
    """Value per signal the supervisor works with: fresh and good, or the held last good
    sample, or None (stale, missing, or bad for more than one period)."""
    held: tuple[HeldValue | None, ...]
    """Last good sample per signal, for the next state."""
    n_held: int
    """How many signals use a held value this call (for the stats)."""
    hard: list[Finding]
    """Critical signals bad for more than one period: R-hard."""
    blockers: list[Finding]
    """Critical signals bridged by a held value: block entry only."""


def check_signals(
    held_before: tuple[HeldValue | None, ...],
    inputs: SupervisorInputs,
    now: float,
    limits: Limits,
) -> SignalCheck:
    """Freshness, validity and hold-last-good for every signal (Part B rows 1 and 2).

    A stale signal is None here; :func:`stale_causes` reports it. A fresh bad sample (status
    not VALID, out of range, or a vehicle-speed jump) is bridged by the last good sample when
    both are within ``invalid_hold_periods`` periods: exactly one bad sample in a row.
    """
    held = list(held_before)
    eff: dict[str, float | None] = {}
    hard: list[Finding] = []
    blockers: list[Finding] = []
    n_held = 0
    for i, (spec, r) in enumerate(zip(SIGNALS, signal_readings(inputs))):
        if r is None:
            eff[spec.name] = None
            continue
        if not age_ok(r, spec, limits):
            eff[spec.name] = None  # stale: reported by stateless_causes
            continue
        period = limits._period_by_pgn[spec.pgn]
        sample_s = now - r.age_s
        last = held[i]
        good = r.status is SignalStatus.VALID and plausible(spec, r.value, limits)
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
    return SignalCheck(eff, tuple(held), n_held, hard, blockers)
