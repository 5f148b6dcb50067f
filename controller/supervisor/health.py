"""Health checks beyond the signal values: frame integrity, sends and bus, the policy output and
the conditions that latch FAULT (Part B rows 3-7, 9 and 10).

Each check takes the previous state and this call's inputs and returns what it found plus the
counters for the next state; none of them decides a mode (that is
:mod:`controller.supervisor.machine`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.supervisor.datatypes import (
    FrameHealth,
    PolicyProposal,
    SupervisorInputs,
    SupervisorState,
)
from controller.supervisor.enums import CRITICAL_PGNS, TORQUE_RANGE_PCT, XBR_MIN_MPS2, Cause
from controller.supervisor.limits import Limits
from controller.supervisor.signals import PGNS, Finding, finite

# --- frame integrity (rows 3 and 4) ----------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FrameCheck:
    """Outcome of :func:`check_frames`: counters for the next state and the findings."""

    counts: tuple[FrameHealth | None, ...]
    strikes: tuple[int, ...]
    dlc: tuple[int, ...]
    hard: list[Finding]
    blockers: list[Finding]


_NO_FRAMES = FrameHealth()


def check_frames(state: SupervisorState, inputs: SupervisorInputs, limits: Limits) -> FrameCheck:
    """Counter/checksum strikes and consecutive wrong-length frames, from cumulative counts.

    Within one call the order of good and bad frames is unknown, so the worst case is assumed:
    the bad frames first, then the good ones.
    """
    counts = list(state.frame_counts)
    strikes = list(state.counter_strikes)
    dlc = list(state.dlc_consecutive)
    hard: list[Finding] = []
    blockers: list[Finding] = []
    health = inputs.frame_health
    strikes_max, dlc_max = limits.counter_strikes_max, limits.wrong_dlc_consecutive_max
    for j, pgn in enumerate(PGNS):
        fh = health.get(pgn)
        if fh is None:
            continue
        old = counts[j] or _NO_FRAMES
        d_good = max(0, fh.good_frames - old.good_frames)
        d_dlc = max(0, fh.wrong_dlc_frames - old.wrong_dlc_frames)
        d_bad = max(0, fh.bad_counter_frames - old.bad_counter_frames) + max(
            0, fh.bad_checksum_frames - old.bad_checksum_frames
        )
        counts[j] = fh
        # Worst-case order inside one call: the bad frames first, then the good ones.
        peak = min(strikes_max, strikes[j] + d_bad)
        strikes[j] = max(0, peak - d_good)
        dlc[j] = d_dlc if d_good > 0 else min(dlc[j] + d_dlc, 1_000_000)
        if pgn not in CRITICAL_PGNS:
            continue
        if peak >= strikes_max:
            hard.append(
                (
                    Cause.FRAME_INTEGRITY,
                    f"{pgn.name} counter/checksum strikes reached {strikes_max}",
                )
            )
        elif strikes[j] > 0:
            blockers.append((Cause.FRAME_INTEGRITY, f"{pgn.name} strikes {strikes[j]}"))
        if dlc[j] >= dlc_max:
            hard.append(
                (Cause.FRAME_INTEGRITY, f"{pgn.name} {dlc[j]} consecutive frames of wrong length")
            )
    return FrameCheck(tuple(counts), tuple(strikes), tuple(dlc), hard, blockers)


# --- sends and bus (row 5) -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SendCheck:
    """Outcome of :func:`check_sends`."""

    send_streak: int
    exit_requested: bool
    hard: list[Finding]
    blockers: list[Finding]


def check_sends(state: SupervisorState, inputs: SupervisorInputs, limits: Limits) -> SendCheck:
    """A failed send in ``send_failures_max`` consecutive calls hands back and requests exit;
    a single failure only blocks entry; bus loss requests exit (latched)."""
    hard: list[Finding] = []
    blockers: list[Finding] = []
    send_streak = state.send_fail_streak + 1 if inputs.send_failed else 0
    if send_streak >= limits.send_failures_max:
        hard.append((Cause.SEND_FAILURE, f"{send_streak} consecutive steps with failed sends"))
    elif send_streak:
        blockers.append((Cause.SEND_FAILURE, "a send failed"))
    exit_req = state.exit_requested or inputs.bus_lost or send_streak >= limits.send_failures_max
    if exit_req:
        blockers.append((Cause.BUS_LOSS if inputs.bus_lost else Cause.SEND_FAILURE, "exiting"))
    return SendCheck(send_streak, exit_req, hard, blockers)


# --- policy output (rows 6 and 10) -----------------------------------------------------------


def proposal_problem(p: PolicyProposal) -> str | None:
    """What makes ``p`` invalid (non-number, NaN/inf, outside the J1939 ranges, gear not in
    {-1, 0, 1}), or None if it is a valid proposal."""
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
class PolicyCheck:
    """Outcome of :func:`check_policy`."""

    good_proposal: PolicyProposal | None
    """The proposal if it is fresh and valid, else None (the safe value is used)."""
    last_seq: int | None
    bad_streak: int
    bad_times: tuple[float, ...]
    new_violation: bool
    """A new (not yet judged) ``seq`` was invalid this call."""
    note: str
    """Text for the reason when the output was invalid ("" otherwise)."""
    hard: list[Finding]
    blockers: list[Finding]


def check_policy(
    state: SupervisorState, proposal: PolicyProposal | None, now: float, limits: Limits
) -> PolicyCheck:
    """Judge the proposal: missing or stale is R-hard (row 10); invalid uses the safe value
    and counts once per ``seq`` towards the FAULT thresholds (row 6)."""
    hard: list[Finding] = []
    blockers: list[Finding] = []
    good_proposal: PolicyProposal | None = None
    last_seq = state.last_policy_seq
    bad_streak = state.policy_bad_streak
    bad_times = tuple(x for x in state.policy_bad_times_s if now - x < limits.policy_bad_window_s)
    new_violation = False
    note = ""
    if proposal is None:
        hard.append((Cause.POLICY_STALE, "no policy output"))
    else:
        age = now - proposal.timestamp_s if finite(proposal.timestamp_s) else math.nan
        if not (finite(age) and 0.0 <= age <= limits.policy_max_age_s):
            hard.append((Cause.POLICY_STALE, f"policy output age {age!r} s"))
        else:
            problem = proposal_problem(proposal)
            is_new = proposal.seq != last_seq
            last_seq = proposal.seq
            if problem is None:
                good_proposal = proposal
                if is_new:
                    bad_streak = 0
            else:
                note = f"policy output invalid ({problem}): safe value used"
                blockers.append((Cause.POLICY_INVALID, note))
                if is_new:
                    new_violation = True
                    bad_streak += 1
                    bad_times = (*bad_times, now)
    return PolicyCheck(
        good_proposal, last_seq, bad_streak, bad_times, new_violation, note, hard, blockers
    )


# --- latched faults (rows 6, 7 and 9) --------------------------------------------------------


def latched_faults(
    state: SupervisorState, inputs: SupervisorInputs, policy: PolicyCheck, limits: Limits
) -> list[Finding]:
    """Conditions that latch FAULT: address conflict, verification lost, repeated bad output."""
    out: list[Finding] = []
    if inputs.foreign_sa_frame:
        out.append((Cause.ADDRESS_CONFLICT, "frame with our source address not sent by us"))
    if state.model_was_verified and not inputs.model_verified:
        out.append((Cause.MODEL_NOT_VERIFIED, "model verification lost"))
    if policy.bad_streak >= limits.policy_bad_consecutive_max:
        out.append((Cause.POLICY_FAULT, f"{policy.bad_streak} consecutive invalid policy outputs"))
    elif len(policy.bad_times) >= limits.policy_bad_window_max:
        out.append(
            (
                Cause.POLICY_FAULT,
                f"{len(policy.bad_times)} invalid policy outputs within "
                f"{limits.policy_bad_window_s:g} s",
            )
        )
    return out
