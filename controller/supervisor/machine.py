"""The mode machine: :func:`step` and one function per row of the mode table in docs/safety.md.

``step`` first rejects a bad clock, then gathers every check of this call into an
:class:`Observation` (signals, frames, sends, policy, latched faults), then lets the current mode
decide::

    clock not finite / backwards        -> _clock_fault       (hand back, nothing else judged)
    FAULT, or a latching condition      -> _fault             (latched until restart)
    ACTIVE                              -> _active            (R-hard, R-soft or the command)
    PASSIVE / FALLBACK                  -> _passive_or_fallback (hold, wait, or enter ACTIVE)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from controller.supervisor.active import active_command
from controller.supervisor.datatypes import (
    Command,
    PolicyProposal,
    SupervisorInputs,
    SupervisorState,
    SupervisorStats,
    bump_stats,
    evolve,
    handback_command,
)
from controller.supervisor.enums import Cause, Mode, cause_flags, cause_texts
from controller.supervisor.health import check_frames, check_policy, check_sends, latched_faults
from controller.supervisor.limits import Limits
from controller.supervisor.signals import (
    PGNS,
    SIGNALS,
    Finding,
    check_signals,
    finite,
    raw_values,
    stateless_causes,
    value_causes,
)

#: State fields of every mode but ACTIVE: no ramp, no brake demand, no pending shift.
_PASSIVE_FIELDS: Mapping[str, object] = dict(
    releasing_since_s=None,
    torque_offset_pct=0.0,
    rt_ref_offset_pct=0.0,
    rt_ref_s=None,
    brake_accel_mps2=0.0,
    pending_shift=None,
)

Outcome = tuple[SupervisorState, Command, str]


def initial_state() -> SupervisorState:
    """State at start-up (and after a restart, the only way to clear FAULT)."""
    return SupervisorState(
        held=(None,) * len(SIGNALS),
        frame_counts=(None,) * len(PGNS),
        counter_strikes=(0,) * len(PGNS),
        dlc_consecutive=(0,) * len(PGNS),
    )


@dataclass(frozen=True, slots=True)
class Observation:
    """Everything one call found, before the mode decides what to do with it."""

    t: float
    """This call's time."""
    dt: float
    """Time since the last call, capped at ``control_period_s`` (for rate limits)."""
    eff: dict[str, float | None]
    """Values with held samples (see :func:`check_signals`)."""
    raw: dict[str, float | None]
    """Only fresh, valid, plausible values."""
    hard: list[Finding]
    """R-hard in ACTIVE; block entry otherwise."""
    blockers: list[Finding]
    """Block entry only."""
    fault_items: list[Finding]
    """Conditions that latch FAULT now."""
    good_proposal: PolicyProposal | None
    policy_note: str
    exit_requested: bool
    stats: SupervisorStats
    """Stats with this call's step, held samples and policy violations counted."""
    base: dict[str, object]
    """State fields every outcome of this call sets (counters, memory of this call)."""


def step(
    state: SupervisorState,
    inputs: SupervisorInputs,
    proposal: PolicyProposal | None,
    limits: Limits,
) -> Outcome:
    """One supervisor call: returns (new state, command to send, reason).

    ``proposal`` is the latest policy output (None if there is none). The same proposal may be
    passed to several calls (10 ms ticks between 100 ms policy steps); it is judged once per
    ``seq``. ``reason`` always describes the outcome; log it when the mode changes.
    """
    now = inputs.now_s
    if not finite(now) or (state.now_s is not None and now < state.now_s):
        return _clock_fault(state, inputs)
    obs = observe(state, inputs, proposal, float(now), limits)
    if state.mode is Mode.FAULT or obs.fault_items:
        return _fault(state, obs)
    if state.mode is Mode.ACTIVE:
        return _active(state, inputs, obs, limits)
    return _passive_or_fallback(state, inputs, obs, limits)


def observe(
    state: SupervisorState,
    inputs: SupervisorInputs,
    proposal: PolicyProposal | None,
    t: float,
    limits: Limits,
) -> Observation:
    """Run every check of one call (Part B rows 1-10) and collect the next state's counters.

    The order of the findings is the order of the reason texts: signals held or lost, stale
    inputs and process flags, value conditions, frames, sends, policy.
    """
    prev = state.now_s
    dt = 0.0 if prev is None else min(t - prev, limits.control_period_s)
    sig = check_signals(state.held, inputs, t, limits)
    raw = raw_values(inputs, limits)
    frames = check_frames(state, inputs, limits)
    sends = check_sends(state, inputs, limits)
    policy = check_policy(state, proposal, t, limits)
    hard = [
        *sig.hard,
        *stateless_causes(inputs, limits, raw),
        *value_causes(sig.effective, limits),
        *frames.hard,
        *sends.hard,
        *policy.hard,
    ]
    blockers = [*sig.blockers, *frames.blockers, *sends.blockers, *policy.blockers]
    stats = bump_stats(
        state.stats,
        steps=1,
        held_samples=sig.n_held,
        policy_violations=int(policy.new_violation),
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
        exit_requested=sends.exit_requested,
        held=sig.held,
        frame_counts=frames.counts,
        counter_strikes=frames.strikes,
        dlc_consecutive=frames.dlc,
        send_fail_streak=sends.send_streak,
        last_policy_seq=policy.last_seq,
        policy_bad_streak=policy.bad_streak,
        policy_bad_times_s=policy.bad_times,
        last_gear=last_gear,
        last_gear_change_s=last_gear_change_s,
    )
    return Observation(
        t=t,
        dt=dt,
        eff=sig.effective,
        raw=raw,
        hard=hard,
        blockers=blockers,
        fault_items=latched_faults(state, inputs, policy, limits),
        good_proposal=policy.good_proposal,
        policy_note=policy.note,
        exit_requested=sends.exit_requested,
        stats=stats,
        base=base,
    )


# --- one function per mode ----------------------------------------------------------------------


def _clock_fault(state: SupervisorState, inputs: SupervisorInputs) -> Outcome:
    """A time that is not finite or goes backwards is a loop bug: hand back.

    Nothing else is evaluated: ages are meaningless without a valid now. The time of the state
    does not move, so the next valid call is judged against the last good time. A frame with
    our source address still latches FAULT.
    """
    now, prev = inputs.now_s, state.now_s
    fault_causes, fault_reason = state.fault_causes, state.fault_reason
    if inputs.foreign_sa_frame and state.mode is not Mode.FAULT:
        fault_causes = Cause.ADDRESS_CONFLICT
        fault_reason = "frame with our source address not sent by us"
    if fault_causes:
        mode = Mode.FAULT
    else:
        mode = Mode.FALLBACK if state.mode is Mode.ACTIVE else state.mode
    exit_req = state.exit_requested or inputs.bus_lost
    new = evolve(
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
        stats=bump_stats(state.stats, steps=1, hard_handbacks=int(state.mode is Mode.ACTIVE)),
    )
    reason = f"{mode.name}: clock fault (now_s {now!r} after {prev!r})"
    return new, handback_command(mode, Cause.CLOCK | fault_causes, exit_req), reason


def _fault(state: SupervisorState, obs: Observation) -> Outcome:
    """FAULT: latched until restart; the first latching condition is the reason kept."""
    fault_causes = state.fault_causes | cause_flags(obs.fault_items)
    fault_reason = state.fault_reason or cause_texts(obs.fault_items)
    new = evolve(
        state,
        **obs.base,
        **_PASSIVE_FIELDS,
        mode=Mode.FAULT,
        mode_since_s=state.mode_since_s if state.mode is Mode.FAULT else obs.t,
        healthy_since_s=None,
        fault_causes=fault_causes,
        fault_reason=fault_reason,
        stats=bump_stats(obs.stats, hard_handbacks=int(state.mode is Mode.ACTIVE)),
    )
    cmd = handback_command(Mode.FAULT, fault_causes | cause_flags(obs.hard), obs.exit_requested)
    return new, cmd, f"FAULT (latched until restart): {fault_reason}"


def _leave_active(
    state: SupervisorState, obs: Observation, mode: Mode, causes: Cause, reason: str, **count: int
) -> Outcome:
    """ACTIVE -> ``mode`` with the hand-back command in this call (``count``: the stat)."""
    new = evolve(
        state,
        **obs.base,
        **_PASSIVE_FIELDS,
        mode=mode,
        mode_since_s=obs.t,
        healthy_since_s=None,
        stats=bump_stats(obs.stats, **count),
    )
    return new, handback_command(mode, causes, obs.exit_requested), reason


def _active(
    state: SupervisorState, inputs: SupervisorInputs, obs: Observation, limits: Limits
) -> Outcome:
    """ACTIVE: any R-hard condition -> FALLBACK in this call; eco off or a release request ->
    R-soft ramp back to the driver's demand (PASSIVE when done or after
    ``soft_handback_max_s``); otherwise the proposal through the envelope."""
    t = obs.t
    if obs.hard:
        reason = f"FALLBACK (hard hand-back): {cause_texts(obs.hard)}"
        return _leave_active(
            state, obs, Mode.FALLBACK, cause_flags(obs.hard), reason, hard_handbacks=1
        )
    releasing_since = state.releasing_since_s
    release_text = ""
    if not inputs.eco_enable or inputs.release_requested:
        release_text = "eco switched off" if not inputs.eco_enable else "release requested"
        if releasing_since is None:
            releasing_since = t
    releasing = releasing_since is not None
    causes = Cause.DRIVER_RELEASE if releasing else Cause.NONE
    if obs.good_proposal is None:
        causes |= Cause.POLICY_INVALID
    if releasing and t - releasing_since >= limits.soft_handback_max_s:
        reason = "PASSIVE: soft hand-back timed out, override disabled"
        return _leave_active(state, obs, Mode.PASSIVE, causes, reason, soft_handbacks=1)
    act = active_command(
        state, obs.eff, obs.raw, obs.good_proposal, releasing, False, t, obs.dt, causes, limits
    )
    if releasing and act.released:
        reason = "PASSIVE: soft hand-back complete (torque back at driver's demand)"
        return _leave_active(state, obs, Mode.PASSIVE, causes, reason, soft_handbacks=1)
    new = evolve(
        state,
        **obs.base,
        **act.state_fields(),
        mode=Mode.ACTIVE,
        mode_since_s=state.mode_since_s,
        healthy_since_s=None,
        releasing_since_s=releasing_since,
        stats=bump_stats(
            obs.stats,
            torque_clamps=int(act.clamped),
            shift_requests=int(act.shift_requested),
            shifts_blocked=int(act.shift_blocked),
            shift_ack_timeouts=int(act.shift_timeout),
        ),
    )
    notes = list(act.notes)
    if obs.policy_note:
        notes.insert(0, obs.policy_note)
    if releasing:
        notes.insert(0, f"soft hand-back ({release_text or 'in progress'})")
    return new, act.command, "ACTIVE" + (": " + "; ".join(notes) if notes else "")


def _passive_or_fallback(
    state: SupervisorState, inputs: SupervisorInputs, obs: Observation, limits: Limits
) -> Outcome:
    """FALLBACK: hand-back for ``fallback_hold_s``, then PASSIVE. PASSIVE: hand-back; enter
    ACTIVE on a rising edge of eco enable after ``entry_hold_s`` of healthy data."""
    t = obs.t
    problems = obs.hard + obs.blockers
    if inputs.release_requested:
        problems.append((Cause.DRIVER_RELEASE, "release requested"))
    healthy = not problems
    healthy_since = None
    if healthy:
        healthy_since = t if state.healthy_since_s is None else state.healthy_since_s
    mode, mode_since = state.mode, state.mode_since_s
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
        return _enter(state, obs, healthy_for, limits)
    new = evolve(
        state,
        **obs.base,
        **_PASSIVE_FIELDS,
        mode=mode,
        mode_since_s=mode_since if mode_since is not None else t,
        healthy_since_s=healthy_since,
    )
    cmd = handback_command(mode, cause_flags(problems), obs.exit_requested)
    reason = _waiting_reason(
        mode, state.mode, problems, edge, inputs.eco_enable, healthy_for, limits
    )
    return new, cmd, reason


def _enter(state: SupervisorState, obs: Observation, healthy_for: float, limits: Limits) -> Outcome:
    """PASSIVE -> ACTIVE. dt = 0 on entry: the first ACTIVE command equals what the engine
    already gets (bumpless); the proposal ramps in from the next call."""
    act = active_command(
        state, obs.eff, obs.raw, obs.good_proposal, False, True, obs.t, 0.0, Cause.NONE, limits
    )
    new = evolve(
        state,
        **obs.base,
        **act.state_fields(),
        mode=Mode.ACTIVE,
        mode_since_s=obs.t,
        healthy_since_s=None,
        releasing_since_s=None,
        stats=bump_stats(
            obs.stats,
            activations=1,
            shift_requests=int(act.shift_requested),
            shifts_blocked=int(act.shift_blocked),
        ),
    )
    reason = f"ACTIVE: entered on eco-enable edge after {healthy_for:.2f} s healthy"
    return new, act.command, reason


def _waiting_reason(
    mode: Mode,
    prev_mode: Mode,
    problems: list[Finding],
    edge: bool,
    eco_enable: bool,
    healthy_for: float,
    limits: Limits,
) -> str:
    """Why a PASSIVE / FALLBACK call did not enter ACTIVE."""
    if problems:
        reason = f"{mode.name}: entry blocked: {cause_texts(problems)}"
    elif edge:
        reason = (
            f"{mode.name}: eco-enable edge ignored: healthy for {healthy_for:.2f} s "
            f"< {limits.entry_hold_s:g} s (release and press again)"
        )
    elif eco_enable:
        reason = f"{mode.name}: ready, eco enable already on: release and press again to engage"
    else:
        reason = f"{mode.name}: ready, waiting for eco enable"
    if mode is not prev_mode and prev_mode is Mode.FALLBACK:
        reason = f"{mode.name}: fallback over; " + reason.split(": ", 1)[1]
    return reason
