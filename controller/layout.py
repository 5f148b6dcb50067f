"""Compile a DBC (any DBC, through cantools) into plain bit layouts.

The layouts are pure data: where each signal's bits are, how to scale them and how to classify
its raw values. Both the hot-path codec (``controller.codec``, one frame at a time) and the
vectorised log decoder build on these, so they cannot disagree about a signal.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from controller import j1939

if TYPE_CHECKING:  # cantools is imported when a DBC is parsed (start-up of log decoding)
    import cantools


class LayoutError(ValueError):
    """The DBC has something this layout compiler cannot represent; the message says what."""


@dataclass(frozen=True)
class SignalLayout:
    """One signal's bits and scaling.

    ``shift`` is the right shift that brings the signal's LSB to bit 0 of the frame read as one
    integer: little-endian frames are read with ``int.from_bytes(data, "little")``, big-endian
    (Motorola) signals from ``int.from_bytes(data, "big")``.
    """

    name: str
    index: int
    length: int
    shift: int
    little_endian: bool
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    unit: str
    spn: int | None
    j1939: bool
    """Apply J1939 not-available / error ranges to the raw value (unsigned J1939 data fields)."""
    choices: dict[int, str] = field(default_factory=dict)
    choice_status: dict[int, j1939.Status] = field(default_factory=dict)
    """Status of raw values named in the value table (may be above the generic valid range)."""

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    @property
    def max_valid_raw(self) -> int:
        """Largest raw value that is data under the J1939 range rule (all values if not J1939)."""
        return j1939.max_valid_raw(self.length) if self.j1939 else self.mask

    def status_of(self, raw: int) -> j1939.Status:
        """Status of an (unsigned) raw value."""
        if not self.j1939:
            return j1939.Status.VALID
        named = self.choice_status.get(raw)
        if named is not None:
            return named
        return j1939.classify_raw(raw, self.length)

    @property
    def not_available_raw(self) -> int:
        """The raw value sent for "not available" (all ones, as J1939 transmits unused data)."""
        return self.mask


@dataclass(frozen=True)
class MessageLayout:
    name: str
    frame_id: int
    is_extended: bool
    length: int
    j1939: bool
    cycle_time_ms: int | None
    timeout_ms: int | None
    senders: tuple[str, ...]
    signals: tuple[SignalLayout, ...]
    unused_ones: int
    """Little-endian integer with a 1 in every bit that no signal uses (J1939 sends 1s there)."""

    @property
    def pgn(self) -> int | None:
        return j1939.pgn_of(self.frame_id) if self.j1939 else None

    @property
    def source_address(self) -> int | None:
        return j1939.source_address(self.frame_id) if self.j1939 else None

    def signal(self, name: str) -> SignalLayout:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"message {self.name} has no signal {name!r}")


def default_dbc_path() -> Path:
    """The shipped ecoshift DBC (``dbc/ecoshift.dbc``, packaged as ``controller/ecoshift.dbc``)."""
    return Path(str(resources.files("controller").joinpath("ecoshift.dbc")))


def _signal_layout(msg, sig, index: int, message_is_j1939: bool) -> SignalLayout:
    if sig.is_float:
        raise LayoutError(f"{msg.name}.{sig.name}: IEEE float signals are not supported yet")
    length = sig.length
    if sig.byte_order == "little_endian":
        shift = sig.start
        little = True
    else:
        # DBC Motorola start bit = MSB in "sawtooth" numbering (bit 7 of byte 0 is the first).
        msb_linear = (sig.start // 8) * 8 + (7 - sig.start % 8)
        shift = msg.length * 8 - (msb_linear + length)
        little = False
    if shift < 0 or shift + length > msg.length * 8:
        raise LayoutError(f"{msg.name}.{sig.name}: bits outside the {msg.length}-byte frame")
    semantics = None
    if sig.dbc is not None and "J1939Semantics" in sig.dbc.attributes:
        semantics = sig.dbc.attributes["J1939Semantics"].value
    is_raw = semantics in (1, "Raw")
    j = message_is_j1939 and not sig.is_signed and not is_raw
    choices = {int(k): str(v) for k, v in (sig.choices or {}).items()}
    choice_status = {k: j1939.classify_choice(v) for k, v in choices.items()} if j else {}
    return SignalLayout(
        name=sig.name,
        index=index,
        length=length,
        shift=shift,
        little_endian=little,
        signed=sig.is_signed,
        scale=sig.scale,
        offset=sig.offset,
        minimum=sig.minimum,
        maximum=sig.maximum,
        unit=sig.unit or "",
        spn=sig.spn,
        j1939=j,
        choices=choices,
        choice_status=choice_status,
    )


def compile_message(msg) -> MessageLayout:
    """Compile one cantools message; multiplexed messages are refused with a clear error."""
    if msg.is_multiplexed():
        raise LayoutError(f"{msg.name}: multiplexed messages are not supported yet")
    if msg.is_container:
        raise LayoutError(f"{msg.name}: container messages are not supported")
    is_j1939 = msg.protocol == "j1939" and msg.is_extended_frame
    signals = tuple(_signal_layout(msg, s, i, is_j1939) for i, s in enumerate(msg.signals))
    used_le = 0
    for s in signals:
        if s.little_endian:
            used_le |= s.mask << s.shift
        else:
            be_bits = s.mask << s.shift
            used_le |= int.from_bytes(be_bits.to_bytes(msg.length, "big"), "little")
    unused = ((1 << (8 * msg.length)) - 1) & ~used_le
    timeout = None
    if msg.dbc is not None and "EcoTimeoutMs" in msg.dbc.attributes:
        timeout = int(msg.dbc.attributes["EcoTimeoutMs"].value) or None
    return MessageLayout(
        name=msg.name,
        frame_id=msg.frame_id,
        is_extended=msg.is_extended_frame,
        length=msg.length,
        j1939=is_j1939,
        cycle_time_ms=msg.cycle_time,
        timeout_ms=timeout,
        senders=tuple(msg.senders),
        signals=signals,
        unused_ones=unused,
    )


def load_database(
    path: str | Path | None = None, strict: bool = True
) -> cantools.database.Database:
    """Load a DBC with cantools; the error names the file."""
    import cantools

    path = Path(path) if path is not None else default_dbc_path()
    if not path.is_file():  # the same "<path>: no such ... file" as logs, cycles and policies
        raise FileNotFoundError(f"{path}: no such DBC file")
    try:
        return cantools.database.load_file(str(path), strict=strict)
    except FileNotFoundError:
        raise
    except Exception as exc:  # cantools raises several types; name the file in every case
        raise LayoutError(f"{path}: cannot load DBC: {exc}") from exc


def compile_database(
    db: cantools.database.Database, skip_unsupported: bool = False
) -> tuple[list[MessageLayout], dict[str, str]]:
    """Compile every message. Returns (layouts, {message name: reason} for skipped ones)."""
    layouts: list[MessageLayout] = []
    skipped: dict[str, str] = {}
    for msg in db.messages:
        try:
            layouts.append(compile_message(msg))
        except LayoutError as exc:
            if not skip_unsupported:
                raise
            skipped[msg.name] = str(exc)
    return layouts, skipped
