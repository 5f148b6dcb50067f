"""J1939 constants and the enums of the supervisor's interface.

These are properties of the messages (TSC1, TC1, XBR, EcoStatus), not configuration: they never
change with :class:`~controller.supervisor.limits.Limits`. The enum values are the DBC's raw
values, so the loop can encode them directly.
"""

from __future__ import annotations

import enum

# --- J1939 constants (not configuration: they are properties of the messages) ---------------

#: TSC1 SPN 518 + SPN 4191: 1 %/bit plus a 0.125 %/bit fractional part.
TORQUE_RESOLUTION_PCT = 0.125
#: TSC1 SPN 518 range, % of the engine reference torque (EC1 SPN 544).
TORQUE_RANGE_PCT = (-125.0, 125.0)
#: XBR SPN 2920 resolution and lower end, m/s^2.
XBR_RESOLUTION_MPS2 = 1.0 / 2048.0
XBR_MIN_MPS2 = -15.687

#: Tolerance for comparisons on the TSC1 and XBR grids.
EPS = 1e-9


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


def cause_flags(items: list[tuple[Cause, str]]) -> Cause:
    """The union of the causes in ``items`` (a list of (cause, text) findings)."""
    c = Cause.NONE
    for flag, _ in items:
        c |= flag
    return c


def cause_texts(items: list[tuple[Cause, str]]) -> str:
    """The texts of ``items``, each once, in order, joined by "; " (for the reason)."""
    seen: list[str] = []
    for _, msg in items:
        if msg not in seen:
            seen.append(msg)
    return "; ".join(seen)
