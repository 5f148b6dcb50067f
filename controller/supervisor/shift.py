"""Shift interlocks (Part B row 6): when a one-gear shift may be requested, and the TC1 request
of one ACTIVE call (repeat until acknowledged, withdraw when infeasible, dwell between shifts).

:func:`shift_block_reason` and :func:`predicted_engine_speed_rpm` are public: the plant or an
evaluation can apply the same rule as the supervisor.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from controller.supervisor.datatypes import PendingShift, PolicyProposal, SupervisorState
from controller.supervisor.enums import GearRequest
from controller.supervisor.limits import Limits
from controller.supervisor.signals import SHIFT_SIGNALS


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


#: TC1 request for the paper's u_g = +1 / -1.
SHIFT_REQUEST = {1: GearRequest.UPSHIFT_1, -1: GearRequest.DOWNSHIFT_1}


@dataclass(frozen=True, slots=True)
class GearDecision:
    """The TC1 request of one ACTIVE call and what it changes in the state and stats."""

    request: GearRequest
    pending: PendingShift | None
    last_request_s: float | None
    requested: bool
    """A new shift request was issued (stats)."""
    blocked: bool
    """The policy asked for a shift the interlocks refused (stats)."""
    timeout: bool
    """A pending request was dropped unacknowledged (stats)."""
    notes: tuple[str, ...]


def gear_request(
    state: SupervisorState,
    raw: Mapping[str, float | None],
    proposal: PolicyProposal | None,
    pending: PendingShift | None,
    safe_now: bool,
    releasing: bool,
    now: float,
    limits: Limits,
) -> GearDecision:
    """TC1 for one ACTIVE call, from fresh, valid (never held) gear data.

    TAKE_NO_ACTION when the output is being replaced by the safe value, the gear data is not
    fresh, or the TCM is shifting (let it finish); HOLD while releasing. A pending request is
    repeated until the gear changes (acknowledged), ``shift_ack_timeout_s`` passes, or it
    becomes infeasible; otherwise the policy's u_g is checked by :func:`shift_block_reason`
    with the dwell since our last request or the last observed gear change.
    """
    notes: list[str] = []
    last_req = state.last_shift_request_s
    shift_requested = shift_blocked = shift_timeout = False
    gear, sip, shaft = (raw[n] for n in SHIFT_SIGNALS)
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
                    req = SHIFT_REQUEST[pending.direction]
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
                    req = SHIFT_REQUEST[u]
                    pending = PendingShift(u, g, now)
                    last_req = now
                    shift_requested = True
    return GearDecision(
        req, pending, last_req, shift_requested, shift_blocked, shift_timeout, tuple(notes)
    )
