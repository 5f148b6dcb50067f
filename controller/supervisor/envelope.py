"""The envelope: authority band, rate limits, quantisation, and the stateless envelope check.

The ACTIVE command's torque and brake demand are computed here (:func:`torque_request`,
:func:`brake_demand`); :func:`envelope_violations` checks any command against the part of the
same envelope that needs no history, so a whole-controller fuzz test can check every frame sent.
Rounding is always towards the driver's demand (torque) or towards no braking (XBR), so it can
never add authority.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.supervisor.datatypes import Command, PolicyProposal, SupervisorInputs
from controller.supervisor.enums import (
    EPS,
    TORQUE_RESOLUTION_PCT,
    XBR_RESOLUTION_MPS2,
    GearRequest,
    Mode,
    OverrideMode,
)
from controller.supervisor.limits import Limits
from controller.supervisor.shift import shift_block_reason
from controller.supervisor.signals import (
    SHIFT_SIGNALS,
    driver_braking,
    finite,
    raw_values,
    stateless_causes,
)

# --- quantisation and band ---------------------------------------------------------------------


def quantize_down(x: float, res: float) -> float:
    """``x`` rounded down to a multiple of ``res`` (with a tolerance for float noise)."""
    return math.floor(x / res + EPS) * res


def torque_on_grid(driver_pct: float, offset_pct: float, hi_pct: float) -> float:
    """The request on the 0.125 % grid, rounded towards the driver's demand.

    The rate-limited offset is kept unrounded in the state; rounding only the command towards
    the driver means rounding can never add authority or speed up a ramp away from the driver.
    """
    res = TORQUE_RESOLUTION_PCT
    x = driver_pct + offset_pct
    q = quantize_down(x, res) if offset_pct >= 0 else math.ceil(x / res - EPS) * res
    if q > hi_pct + EPS:
        q = quantize_down(hi_pct, res)
    return q


def quantize_brake(b: float) -> float:
    """Towards zero (less braking) on the XBR grid; 0.0 means inactive."""
    q = math.ceil(b / XBR_RESOLUTION_MPS2 - EPS) * XBR_RESOLUTION_MPS2
    return 0.0 if q > -XBR_RESOLUTION_MPS2 / 2 else q


def torque_band(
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
    raw = raw_values(inputs, limits)
    for _, msg in stateless_causes(inputs, limits, raw):
        out.append(f"hand-back required: {msg}")
    braking_driver = not limits.brake_hands_back and driver_braking(raw, limits)
    b = command.brake_accel_mps2
    if b is not None:
        if not (finite(b) and limits.brake_min_accel_mps2 - EPS <= b < 0):
            out.append(f"brake demand {b!r} outside [{limits.brake_min_accel_mps2}, 0)")
        elif abs(b / XBR_RESOLUTION_MPS2 - round(b / XBR_RESOLUTION_MPS2)) > 1e-6:
            out.append(f"brake demand {b!r} not on the XBR grid")
        pedal = raw["accel_pedal_pct"]
        if pedal is not None and pedal > limits.xbr_max_accel_pedal_pct:
            out.append(f"brake demand with accelerator at {pedal:g} %")
        if braking_driver:
            out.append("brake demand while the driver brakes")
    t = command.engine_torque_pct
    if t is None or not finite(t):
        out.append(f"torque request {t!r} is not a number")
    else:
        if abs(t / TORQUE_RESOLUTION_PCT - round(t / TORQUE_RESOLUTION_PCT)) > 1e-6:
            out.append(f"torque request {t!r} not on the {TORQUE_RESOLUTION_PCT} % grid")
        if not limits.torque_min_pct - EPS <= t <= limits.torque_max_pct + EPS:
            out.append(
                f"torque request {t:g} % outside [{limits.torque_min_pct:g}, "
                f"{limits.torque_max_pct:g}]"
            )
        ma = raw["max_available_pct"]
        if ma is not None and t > ma + EPS:
            out.append(f"torque request {t:g} % above max available {ma:g} %")
        d = raw["driver_demand_pct"]
        if d is not None:
            lo, hi = torque_band(d, ma, braking_driver, b is not None, limits)
            lo = quantize_down(lo, TORQUE_RESOLUTION_PCT)
            if not lo - EPS <= t <= hi + EPS:
                out.append(f"torque request {t:g} % outside band [{lo:g}, {hi:g}] (driver {d:g})")
    g = command.gear_request
    if not isinstance(g, GearRequest):
        out.append(f"gear request {g!r} is not a GearRequest")
    elif g is not GearRequest.TAKE_NO_ACTION:
        if any(raw[n] is None for n in SHIFT_SIGNALS):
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


# --- the ACTIVE command's torque and brake demand ------------------------------------------------


def rate_limit(prev: float, target: float, away: float, toward: float) -> float:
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


def brake_demand(
    proposal: PolicyProposal | None,
    prev_b: float,
    safe_now: bool,
    releasing: bool,
    no_brake: bool,
    dt: float,
    limits: Limits,
) -> float:
    """XBR demand (<= 0, on the XBR grid; 0 = inactive) for one ACTIVE call.

    Zero at once when the output is replaced by the safe value or ``no_brake`` (the driver
    brakes with ``brake_hands_back`` off, or presses the accelerator); released at the release
    jerk while handing back; otherwise the proposal clamped to ``brake_min_accel_mps2`` and
    jerk-limited (apply slower than release).
    """
    if safe_now or no_brake:
        b = 0.0
    elif releasing:
        b = min(0.0, prev_b + limits.brake_release_jerk_mps3 * dt)
    else:
        target_b = min(0.0, max(limits.brake_min_accel_mps2, float(proposal.brake_accel_mps2)))
        if target_b < prev_b:
            b = max(target_b, prev_b - limits.brake_apply_jerk_mps3 * dt)
        else:
            b = min(target_b, prev_b + limits.brake_release_jerk_mps3 * dt)
    return quantize_brake(b)


@dataclass(frozen=True, slots=True)
class TorqueRequest:
    """The TSC1 torque of one ACTIVE call and the rate-limiter state behind it."""

    torque_pct: float
    """The request on the 0.125 % grid."""
    offset_pct: float
    """Rate-limited, unrounded request - driver's demand (kept in the state)."""
    rt_ref_offset_pct: float
    rt_ref_s: float | None
    clamped: bool
    """The proposal was outside the band and was clamped (stats)."""
    note: str | None
    at_driver: bool
    """The offset is at the point of the band closest to the driver's demand."""


def torque_request(
    driver_pct: float,
    max_available_pct: float | None,
    proposal: PolicyProposal | None,
    prev_offset_pct: float,
    rt_ref_offset_pct: float,
    rt_ref_s: float | None,
    safe_now: bool,
    releasing: bool,
    braking_driver: bool,
    brake_active: bool,
    now: float,
    dt: float,
    limits: Limits,
) -> TorqueRequest:
    """Torque control request for one ACTIVE call, as an offset from the driver's demand.

    Target: the proposal, or the driver's demand when the output is replaced by the safe value
    (at once, no ramp) or while handing back (ramped). The target is clamped to the band, the
    offset moves at ``rate_away`` / ``rate_toward`` and by at most ``rt_max_delta_pct`` away
    from the value at the start of the current ``rt_window_s`` window; the band wins over rates.
    """
    lo, hi = torque_band(driver_pct, max_available_pct, braking_driver, brake_active, limits)
    off_lo, off_hi = lo - driver_pct, hi - driver_pct
    hold_driver = safe_now or releasing
    target = 0.0 if hold_driver else float(proposal.engine_torque_pct) - driver_pct
    target_c = min(off_hi, max(off_lo, target))
    clamped = not hold_driver and abs(target_c - target) > EPS
    note = f"torque {driver_pct + target:g} % clamped to [{lo:g}, {hi:g}]" if clamped else None
    rt_ref = rt_ref_offset_pct
    if safe_now:
        off = target_c
    else:
        off = rate_limit(
            prev_offset_pct,
            target_c,
            limits.rate_away_pct_per_s * dt,
            limits.rate_toward_pct_per_s * dt,
        )
        off = min(max(rt_ref + limits.rt_max_delta_pct, 0.0), off)
        off = max(min(rt_ref - limits.rt_max_delta_pct, 0.0), off)
    off = min(off_hi, max(off_lo, off))  # absolute and authority bounds win over rates
    torque = torque_on_grid(driver_pct, off, hi)
    if rt_ref_s is None or now - rt_ref_s >= limits.rt_window_s:
        rt_ref, rt_ref_s = off, now
    at_driver = abs(off - min(off_hi, max(off_lo, 0.0))) < EPS
    return TorqueRequest(torque, off, rt_ref, rt_ref_s, clamped, note, at_driver)
