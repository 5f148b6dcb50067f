"""Safety supervisor: the pure state machine between the policy and the CAN bus.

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

One job per module (read them in this order; docs/safety.md is the specification):

==============  ===============================================================================
``enums``       J1939 constants and enums: modes, override mode, gear request, PGNs, causes
``limits``      :class:`Limits`, every number enforced, validated on construction
``datatypes``   inputs (:class:`SupervisorInputs`, :class:`PolicyProposal`), :class:`Command`,
                :class:`SupervisorState`
``signals``     signal checks: freshness, validity, plausibility, hold-last-good, overrides,
                speed window and cross-check
``health``      frame integrity, sends and bus, policy output, latching faults
``envelope``    authority band, rate limits, quantisation; :func:`envelope_violations`
``shift``       shift interlocks and the TC1 request
``active``      the ACTIVE command: proposal -> envelope + interlocks
``machine``     :func:`step`: one function per mode
==============  ===============================================================================

Import from the package (``from controller.supervisor import step, Limits``): the names below
are the public interface; the modules' other names may move.
"""

from __future__ import annotations

from controller.supervisor.datatypes import (
    Command,
    FrameHealth,
    HeldValue,
    PendingShift,
    PolicyProposal,
    Reading,
    SupervisorInputs,
    SupervisorState,
    SupervisorStats,
    handback_command,
    torque_nm_to_pct,
)
from controller.supervisor.enums import (
    CRITICAL_PGNS,
    TORQUE_RANGE_PCT,
    TORQUE_RESOLUTION_PCT,
    XBR_MIN_MPS2,
    XBR_RESOLUTION_MPS2,
    Cause,
    GearRequest,
    Mode,
    OverrideMode,
    Pgn,
    SignalStatus,
)
from controller.supervisor.envelope import command_in_envelope, envelope_violations
from controller.supervisor.limits import Limits
from controller.supervisor.machine import initial_state, step
from controller.supervisor.shift import predicted_engine_speed_rpm, shift_block_reason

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
