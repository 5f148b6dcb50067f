"""The ACTIVE command of one call: the policy's proposal passed through the envelope and the
shift interlocks (TSC1 torque control, XBR, TC1).

Also used for the entry call (``entering``: the rate limiters start from the driver's demand
and ``dt = 0``, so the first ACTIVE command equals what the engine already gets: bumpless).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from controller.supervisor.datatypes import Command, PendingShift, PolicyProposal, SupervisorState
from controller.supervisor.enums import Cause, Mode, OverrideMode
from controller.supervisor.envelope import brake_demand, torque_request
from controller.supervisor.limits import Limits
from controller.supervisor.shift import gear_request
from controller.supervisor.signals import driver_braking


@dataclass(frozen=True, slots=True)
class ActiveStep:
    """The ACTIVE command and what it changes in the state and the stats."""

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
    released: bool
    """Offset at the point closest to the driver's demand and no brake demand: a soft
    hand-back may complete."""

    def state_fields(self) -> dict[str, object]:
        """The ``SupervisorState`` fields this command sets."""
        return dict(
            torque_offset_pct=self.torque_offset_pct,
            rt_ref_offset_pct=self.rt_ref_offset_pct,
            rt_ref_s=self.rt_ref_s,
            brake_accel_mps2=self.brake_accel_mps2,
            pending_shift=self.pending_shift,
            last_shift_request_s=self.last_shift_request_s,
        )


def active_command(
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
) -> ActiveStep:
    """The ACTIVE command. ``proposal`` is None when the policy output is invalid this step.

    ``eff`` are the values with held samples (used for the band), ``raw`` only fresh, valid
    ones (used for anything that must never come from a held value: shifts, SPN 3357).
    """
    safe_now = proposal is None and not releasing  # replace by the safe value immediately
    prev_off = 0.0 if entering else state.torque_offset_pct
    prev_b = 0.0 if entering else state.brake_accel_mps2
    rt_ref = 0.0 if entering else state.rt_ref_offset_pct
    rt_ref_s = now if entering else state.rt_ref_s
    pending = None if entering else state.pending_shift

    driver = eff["driver_demand_pct"]
    assert driver is not None  # a missing driver demand is a hand-back cause
    braking_driver = not limits.brake_hands_back and (
        driver_braking(eff, limits) or driver_braking(raw, limits)
    )
    pedal_pressed = any(
        x is not None and x > limits.xbr_max_accel_pedal_pct
        for x in (eff["accel_pedal_pct"], raw["accel_pedal_pct"])
    )

    b = brake_demand(
        proposal, prev_b, safe_now, releasing, braking_driver or pedal_pressed, dt, limits
    )
    tq = torque_request(
        driver,
        raw["max_available_pct"],
        proposal,
        prev_off,
        rt_ref,
        rt_ref_s,
        safe_now,
        releasing,
        braking_driver,
        b < 0,
        now,
        dt,
        limits,
    )
    gear = gear_request(state, raw, proposal, pending, safe_now, releasing, now, limits)

    cmd = Command(
        mode=Mode.ACTIVE,
        override_mode=OverrideMode.TORQUE_CONTROL,
        engine_torque_pct=tq.torque_pct,
        brake_accel_mps2=b if b < 0 else None,
        gear_request=gear.request,
        causes=causes,
    )
    notes = ((tq.note,) if tq.note else ()) + gear.notes
    return ActiveStep(
        command=cmd,
        torque_offset_pct=tq.offset_pct,
        rt_ref_offset_pct=tq.rt_ref_offset_pct,
        rt_ref_s=tq.rt_ref_s,
        brake_accel_mps2=b,
        pending_shift=gear.pending,
        last_shift_request_s=gear.last_request_s,
        notes=notes,
        clamped=tq.clamped,
        shift_requested=gear.requested,
        shift_blocked=gear.blocked,
        shift_timeout=gear.timeout,
        released=tq.at_driver and b == 0.0,
    )
