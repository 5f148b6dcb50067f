"""J1939 identifier arithmetic and the value conventions every decoder must apply.

Pure functions, no DBC needed, so they can be tested on their own and shared by the hot-path
codec (``controller.codec``) and the vectorised log decoder.

Identifier layout (J1939-21, 29 bits): priority (3) | EDP (1) | DP (1) | PF (8) | PS (8) | SA (8).
For PDU1 (PF < 240) the PS byte is a destination address and is not part of the PGN.
"""

from __future__ import annotations

import enum
import re

#: Preferred source addresses used on the ecoshift bus (J1939 table B2).
SA_ENGINE = 0x00
SA_TRANSMISSION = 0x03
SA_BRAKES = 0x0B
SA_CAB = 0x17
SA_CONTROLLER = 0x27
SA_GLOBAL = 0xFF

#: Mask that keeps EDP, DP, PF, PS and SA: the key for "PGN + source address" matching.
PRIORITY_FREE_MASK = 0x03FFFFFF


class Status(enum.IntEnum):
    """Classification of one raw field value (J1939-71 ranges, docs/can.md)."""

    VALID = 0
    NOT_AVAILABLE = 1
    ERROR = 2
    RESERVED = 3
    SPECIFIC = 4  # parameter-specific indicator (0xFB..) with no meaning in the value table


def frame_id(priority: int, pgn: int, source_address: int, destination: int = SA_GLOBAL) -> int:
    """Build a 29-bit CAN ID. For PDU1 PGNs the destination goes into the PS byte."""
    if not 0 <= priority <= 7:
        raise ValueError(f"priority {priority} outside 0..7")
    if not 0 <= pgn <= 0x3FFFF:
        raise ValueError(f"PGN {pgn} outside 0..0x3FFFF")
    if not 0 <= source_address <= 0xFF or not 0 <= destination <= 0xFF:
        raise ValueError(f"address out of range: SA {source_address}, DA {destination}")
    pf = (pgn >> 8) & 0xFF
    if pf < 240:
        pgn = (pgn & 0x3FF00) | destination
    return (priority << 26) | (pgn << 8) | source_address


def pgn_of(can_id: int) -> int:
    """The PGN of a 29-bit ID (PS zeroed for PDU1, where it is a destination address)."""
    pgn = (can_id >> 8) & 0x3FFFF
    if ((pgn >> 8) & 0xFF) < 240:
        pgn &= 0x3FF00
    return pgn


def source_address(can_id: int) -> int:
    return can_id & 0xFF


def destination_address(can_id: int) -> int | None:
    """DA of a PDU1 frame, None for PDU2 (broadcast)."""
    return (can_id >> 8) & 0xFF if ((can_id >> 16) & 0xFF) < 240 else None


def priority_of(can_id: int) -> int:
    return (can_id >> 26) & 0x7


def pgn_key(can_id: int) -> int:
    """Matching key that ignores priority and source address (and the DA of PDU1 frames)."""
    return (can_id & 0x03FFFF00) if ((can_id >> 16) & 0xFF) >= 240 else (can_id & 0x03FF0000)


def max_valid_raw(length: int) -> int:
    """Largest raw value that is data, for an unsigned J1939 field of ``length`` bits.

    n >= 8: the indicator lives in the most significant byte (0x00-0xFA data); 2 <= n < 8:
    all ones is "not available" and all ones but the LSB is "error"; a 1-bit field is all data.
    """
    if length >= 8:
        return (0xFB << (length - 8)) - 1
    if length >= 2:
        return (1 << length) - 3
    return 1


def classify_raw(raw: int, length: int) -> Status:
    """Classify an unsigned raw value with the generic J1939 rule (no value table)."""
    if raw <= max_valid_raw(length):
        return Status.VALID
    if length >= 8:
        top = raw >> (length - 8)
        if top == 0xFF:
            return Status.NOT_AVAILABLE
        if top == 0xFE:
            return Status.ERROR
        if top == 0xFB:
            return Status.SPECIFIC
        return Status.RESERVED
    return Status.NOT_AVAILABLE if raw == (1 << length) - 1 else Status.ERROR


#: Value-table names that mean "no value" rather than a named parameter-specific value
#: (kept for callers that look names up directly; :func:`classify_choice` is the full rule).
CHOICE_STATUS = {
    "notavailable": Status.NOT_AVAILABLE,
    "takenoaction": Status.NOT_AVAILABLE,
    "dontcare": Status.NOT_AVAILABLE,
    "notdefined": Status.RESERVED,
    "error": Status.ERROR,
    "reserved": Status.RESERVED,
}

#: Phrases (in the name squeezed to lowercase letters and digits) that mean "no value":
#: the J1939 "not available" / "don't care" states however a database spells them.
NOT_AVAILABLE_PHRASES = (
    "notavailable",
    "unavailable",
    "notavail",
    "notsupported",
    "unsupported",
    "notinstalled",
    "notapplicable",
    "dontcare",
    "donotcare",
    "takenoaction",
    "signalnotavailable",
)
#: Whole names (squeezed) that mean "not available": common abbreviations.
NOT_AVAILABLE_NAMES = ("na", "sna", "snv", "nv", "invalid", "notvalid", "novalue")
#: Phrases that mark reserved / undefined values.
RESERVED_PHRASES = ("reserved", "notdefined", "undefined")
#: Words that may accompany "error" in the name of the J1939 error indicator.
_ERROR_FILLER = ("indicator", "condition", "state", "signal", "value", "sae", "j1939")
_WORD = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|[0-9]+")


def name_words(name: str) -> list[str]:
    """Lowercase words of a value-table name: separators and camelCase split
    (``"SAEReserved"`` -> sae, reserved; ``"DontCare_TakeNoAction"`` -> dont, care, take, no,
    action)."""
    return [w.lower() for w in _WORD.findall(name)]


def classify_choice(name: str) -> Status:
    """A raw value named in the value table: VALID unless its name says it is not data.

    The rule (docs/decode.md), on the name split into lowercase words:

    1. NOT_AVAILABLE if the words joined contain a "not available" phrase
       (:data:`NOT_AVAILABLE_PHRASES`: ``NotAvailable``, ``Unavailable``, ``NotSupported``,
       ``NotAvailableOrNotSupported``, ``NotAvailableNotInstalled``, ``DontCare_TakeNoAction``,
       ``Take no action``...) or the whole name is an abbreviation such as ``NA`` / ``SNA``;
    2. ERROR if the name is the error indicator: its words are ``error`` (or ``err``) plus at
       most filler words such as ``indicator`` / ``condition`` (``Error``,
       ``Error_Indicator``, ``ErrorCondition``); ``NoError``, ``ErrorActive`` and
       ``SensorError`` name states and are data;
    3. RESERVED if the words contain ``reserved`` / ``notdefined`` / ``undefined``
       (``Reserved``, ``SAEReserved``, ``Reserved_for_SAE``, ``NotDefined``);
    4. otherwise VALID: the value is data even where the generic range rule would call it
       "not available" (a 2-bit heater control with ``3 "HeaterOff"``; TC1 ``0xFB "Upshift"``).
    """
    words = name_words(name)
    joined = "".join(words)
    if any(p in joined for p in NOT_AVAILABLE_PHRASES) or joined in NOT_AVAILABLE_NAMES:
        return Status.NOT_AVAILABLE
    core = [w for w in words if w not in _ERROR_FILLER]
    if core in (["error"], ["err"]):
        return Status.ERROR
    if any(p in joined for p in RESERVED_PHRASES):
        return Status.RESERVED
    return Status.VALID


# --- counter / checksum folds (TSC1 SPN 4206/4207, XBR SPN 3189/3188) -------------------------


def checksum_sum(can_id: int, data: bytes | bytearray, counter: int) -> int:
    """Sum of bytes 1-7, the counter nibble and the four bytes of the 29-bit ID."""
    return (
        sum(data[:7])
        + (counter & 0x0F)
        + (can_id & 0xFF)
        + ((can_id >> 8) & 0xFF)
        + ((can_id >> 16) & 0xFF)
        + ((can_id >> 24) & 0xFF)
    )


def fold_da2018(total: int) -> int:
    """J1939 DA 2018 SPN 4207 fold: a 3-bit result in the 4-bit field."""
    return (((total >> 6) & 0x03) + (total >> 3) + total) & 0x07


def fold_nibble(total: int) -> int:
    """XBR-style nibble fold, used for TSC1 too by several public implementations."""
    return ((total >> 4) + total) & 0x0F


FOLDS = {"da2018": fold_da2018, "nibble": fold_nibble}
