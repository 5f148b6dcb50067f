"""The hot-path J1939 codec: compiled once from the DBC, used for every frame on the bus.

Why not cantools directly: cantools has no J1939 semantics (raw 0xFFFF engine speed decodes to
8191.875 rpm), matches only exact 29-bit IDs, accepts over-long frames silently and takes about
9.5 us per encode+decode here. This codec generates one straight-line Python function per message
from ``controller.layout`` (the same layouts the log decoder uses), so a frame is one
``int.from_bytes`` plus shifts and masks.

Rules (docs/can.md):
- Matching: J1939 messages are matched by PGN *and* source address, ignoring the priority bits
  (``Codec(match="pgn+sa")``, the controller's rule: a TSC1 from another SA is not ours). With
  ``match="pgn"`` the source address is ignored too (logs from other trucks). Non-J1939 messages
  match their exact ID.
- Not-available, error, reserved and unnamed parameter-specific raw values decode to ``None``
  with an explicit :class:`~controller.j1939.Status`; raw values named in the value table (e.g.
  TC1 0xF9 "Upshift1") are data.
- A frame whose length differs from the DBC is rejected (``None``) and counted; unknown IDs are
  ignored and counted; a bad counter/checksum frame is rejected and counted.
- Messages with a counter and checksum (TSC1, XBR) get both computed on encode and checked on
  decode with one configurable fold (:data:`controller.j1939.FOLDS`), shared by both sides.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from controller import j1939
from controller.layout import MessageLayout, SignalLayout, compile_database, load_database

Status = j1939.Status


class CodecError(ValueError):
    """Encoding refused (bad value, unknown message or signal); the text names them."""


@dataclass(frozen=True)
class IntegritySpec:
    """Counter + checksum carried in the last byte of a message (TSC1, XBR)."""

    counter_signal: str
    checksum_signal: str
    fold: str
    """Name of the fold in :data:`controller.j1939.FOLDS` ("da2018" or "nibble")."""
    counter_modulo: int
    """Counter wraps at this value (8 for TSC1: 0..7; 16 for XBR)."""
    not_available_allowed: bool
    """Accept counter = checksum = 15 ("not available"), as the DA requires for TSC1."""


#: Default integrity rules of the ecoshift DBC (docs/can.md §counter and checksum).
DEFAULT_INTEGRITY: dict[str, IntegritySpec] = {
    "TSC1": IntegritySpec("TSC1MessageCounter", "TSC1MessageChecksum", "da2018", 8, True),
    "XBR": IntegritySpec("XBRMessageCounter", "XBRMessageChecksum", "nibble", 16, False),
}


class Reject:
    """Why the last :meth:`Codec.decode` returned ``None`` (cheap string constants)."""

    UNKNOWN_ID = "unknown_id"
    BAD_LENGTH = "bad_length"
    BAD_CHECKSUM = "bad_checksum"
    BAD_COUNTER = "bad_counter"


@dataclass
class CodecStats:
    """What the codec saw. Nothing is dropped without being counted here."""

    messages: dict = field(default_factory=dict, repr=False)
    unknown_ids: Counter = field(default_factory=Counter)
    bad_length: Counter = field(default_factory=Counter)
    bad_checksum: Counter = field(default_factory=Counter)
    bad_counter: Counter = field(default_factory=Counter)

    @property
    def decoded(self) -> Counter:
        """Frames decoded per message (kept on the compiled messages: a cheap increment)."""
        return Counter({n: m.decoded_count for n, m in self.messages.items() if m.decoded_count})

    @property
    def rejected(self) -> int:
        return sum(
            sum(c.values())
            for c in (self.unknown_ids, self.bad_length, self.bad_checksum, self.bad_counter)
        )

    def as_dict(self) -> dict:
        return {
            "decoded": dict(self.decoded),
            "unknown_ids": {f"0x{k:08X}": v for k, v in self.unknown_ids.items()},
            "bad_length": dict(self.bad_length),
            "bad_checksum": dict(self.bad_checksum),
            "bad_counter": dict(self.bad_counter),
        }


class Decoded:
    """One decoded frame: physical values in DBC signal order, ``None`` where not data.

    ``msg["EngSpeed"]`` looks up by name; ``raw`` and ``status`` are computed on demand from the
    frame's bytes (the hot path needs neither).
    """

    __slots__ = ("can_id", "data", "message", "values")

    def __init__(self, message: CompiledMessage, values: tuple, data: bytes, can_id: int):
        self.message = message
        self.values = values
        self.data = data
        self.can_id = can_id

    def __getitem__(self, name: str):
        return self.values[self.message.index[name]]

    def get(self, name: str, default=None):
        v = self.values[self.message.index[name]]
        return default if v is None else v

    @property
    def name(self) -> str:
        return self.message.layout.name

    @property
    def source_address(self) -> int:
        return self.can_id & 0xFF

    @property
    def raw(self) -> tuple[int, ...]:
        return self.message.decode_raw(self.data)

    @property
    def status(self) -> tuple[Status, ...]:
        return tuple(s.status_of(r) for s, r in zip(self.message.layout.signals, self.raw))

    def status_of(self, name: str) -> Status:
        i = self.message.index[name]
        return self.message.layout.signals[i].status_of(self.raw[i])

    def as_dict(self) -> dict[str, float | None]:
        return {s.name: v for s, v in zip(self.message.layout.signals, self.values)}

    def __repr__(self) -> str:
        return f"Decoded({self.name}, {self.as_dict()})"


def _fmt(x: float) -> str:
    return repr(x)


def _gen_decoder(m: MessageLayout, raw_only: bool = False) -> str:
    """Source of ``decode(data) -> values`` (or ``decode_raw(data) -> raw``) for one message."""
    lines = ["def decode_raw(data):" if raw_only else "def decode(data):"]
    if any(s.little_endian for s in m.signals):
        lines.append("    v = from_bytes(data, 'little')")
    if any(not s.little_endian for s in m.signals):
        lines.append("    b = from_bytes(data, 'big')")
    vals, raws = [], []
    for i, s in enumerate(m.signals):
        src = "v" if s.little_endian else "b"
        r = f"r{i}"
        sh = f"({src} >> {s.shift})" if s.shift else src
        lines.append(f"    {r} = {sh} & {s.mask}")
        if s.signed:
            lines.append(f"    if {r} & {1 << (s.length - 1)}: {r} -= {1 << s.length}")
        phys = _phys_expr(s, r)
        if raw_only:
            pass
        elif s.j1939:
            named_valid = sorted(
                k for k, st in s.choice_status.items() if st == Status.VALID and k > s.max_valid_raw
            )
            cond = f"{r} <= {s.max_valid_raw}"
            if named_valid:
                cond = f"({cond} or {r} in {set(named_valid)!r})"
            lines.append(f"    p{i} = {phys} if {cond} else None")
            vals.append(f"p{i}")
        else:
            vals.append(phys)
        raws.append(r)
    lines.append(f"    return ({', '.join(raws if raw_only else vals)},)")
    return "\n".join(lines)


def _phys_expr(s: SignalLayout, r: str) -> str:
    """cantools' ``raw * scale + offset``, exact no-op terms (``* 1``, ``+ 0``) left out."""
    expr = r if s.scale == 1 else f"{r} * {_fmt(s.scale)}"
    if s.offset == 0:
        # int * int stays int in cantools too; an int scale of 1 with offset 0 is the raw value
        return expr if s.scale != 1 or isinstance(s.scale, int) else f"{r} * 1.0"
    return f"{expr} + {_fmt(s.offset)}"


def _raw_expr(s: SignalLayout, x: str) -> str:
    """cantools' ``round((value - offset) / scale)``, no-op terms left out; masked if signed."""
    num = x if s.offset == 0 else f"({x} - {_fmt(s.offset)})"
    raw = f"round({num})" if s.scale == 1 else f"round({num} / {_fmt(s.scale)})"
    return f"({raw} & {s.mask})" if s.signed else raw


def _bounds(s: SignalLayout) -> tuple[float, float]:
    """DBC [min, max], widened by a few ulps: the decoded top raw value of a field may land a
    rounding error above its DBC maximum (64255 * 0.01 - 320 = 322.55000000000007)."""
    lo = -math.inf if s.minimum is None else float(s.minimum)
    hi = math.inf if s.maximum is None else float(s.maximum)
    return lo - 1e-9 * max(1.0, abs(lo)), hi + 1e-9 * max(1.0, abs(hi))


def _gen_encoder(m: MessageLayout) -> str:
    """Source of ``encode(values) -> bytes`` (values in signal order).

    The fast path is one range check over all (numeric) values and one packed integer; in a
    J1939 message a ``None`` (not available: all ones) is packed there too, since the
    controller's frames always carry some (TSC1's speed limit while in torque control). Anything
    else (a value-table name, an out-of-range value, NaN, inf, ``None`` outside J1939) falls
    to ``encode_checked``, which handles or refuses it naming the signal. NaN fails every
    comparison and inf fails one, so neither can reach the packing.
    """
    n = len(m.signals)
    names = [f"x{i}" for i in range(n)]
    unpack = f"    {', '.join(names)}{',' if n == 1 else ''} = values"
    conds = []
    le_terms, be_terms = [str(m.unused_ones)], []
    for i, s in enumerate(m.signals):
        lo, hi = _bounds(s)
        raw = _raw_expr(s, f"x{i}")
        if m.j1939:
            conds.append(f"(x{i} is None or {_fmt(lo)} <= x{i} <= {_fmt(hi)})")
            raw = f"({s.not_available_raw} if x{i} is None else {raw})"
        else:
            conds.append(f"{_fmt(lo)} <= x{i} <= {_fmt(hi)}")
        term = f"({raw} << {s.shift})" if s.shift else raw
        (le_terms if s.little_endian else be_terms).append(term)
    pack = _pack_expr(m, le_terms, be_terms)
    fast = [
        "def encode(values):",
        unpack,
        "    try:",
        f"        if {' and '.join(conds)}:",
        f"            return {pack}",
        "    except TypeError:",
        "        pass",
        "    return encode_checked(values)",
    ]
    slow = ["def encode_checked(values):", unpack]
    le_terms, be_terms = [str(m.unused_ones)], []
    for i, s in enumerate(m.signals):
        x = f"x{i}"
        lo, hi = _bounds(s)
        if s.choices:
            inv = {v: k for k, v in s.choices.items()}
            slow += [
                f"    if {x}.__class__ is str:",
                f"        r{i} = {inv!r}.get({x}, -1)",
                f"        if r{i} < 0:",
                f"            raise CodecError('{m.name}.{s.name}: no value named ' + repr({x}))",
                f"    elif {x} is None:",
            ]
        else:
            slow.append(f"    if {x} is None:")
        if m.j1939:  # J1939 sends all ones for "not available" / "no request"
            slow.append(f"        r{i} = {s.not_available_raw}")
        else:
            slow.append(f"        raise CodecError('{m.name}.{s.name}: a value is required')")
        slow += [
            "    else:",
            "        try:",
            f"            ok = {_fmt(lo)} <= {x} <= {_fmt(hi)}",
            "        except TypeError:",
            "            ok = False",
            "        if not ok:",
            f"            raise CodecError('{m.name}.{s.name}: ' + repr({x}) + "
            f"' outside [{lo}, {hi}] {s.unit}')",
            f"        r{i} = {_raw_expr(s, x)}",
        ]
        term = f"(r{i} << {s.shift})" if s.shift else f"r{i}"
        (le_terms if s.little_endian else be_terms).append(term)
    slow.append(f"    return {_pack_expr(m, le_terms, be_terms)}")
    return "\n".join(slow) + "\n\n\n" + "\n".join(fast)


def _pack_expr(m: MessageLayout, le_terms: list[str], be_terms: list[str]) -> str:
    le = " | ".join(le_terms)
    if not be_terms:
        return f"({le}).to_bytes({m.length}, 'little')"
    be = f"from_bytes(({' | '.join(be_terms)}).to_bytes({m.length}, 'big'), 'little')"
    return f"(({le}) | {be}).to_bytes({m.length}, 'little')"


def _compile(src: str, name: str, func: str) -> Callable:
    scope = {"from_bytes": int.from_bytes, "CodecError": CodecError}
    exec(compile(src, f"<codec {name}>", "exec"), scope)
    return scope[func]


class CompiledMessage:
    """One message's generated encode/decode functions plus its layout and integrity rule."""

    __slots__ = (
        "checksum_index",
        "checksum_shift",
        "counter_index",
        "decode",
        "decode_raw",
        "decoded_count",
        "encode_values",
        "fold",
        "frame_id",
        "index",
        "integrity",
        "layout",
        "length",
    )

    def __init__(self, layout: MessageLayout, integrity: IntegritySpec | None):
        self.layout = layout
        self.frame_id = layout.frame_id
        self.length = layout.length
        self.index = {s.name: s.index for s in layout.signals}
        self.decode = _compile(_gen_decoder(layout), layout.name, "decode")
        self.decode_raw = _compile(_gen_decoder(layout, raw_only=True), layout.name, "decode_raw")
        self.decoded_count = 0
        self.encode_values = _compile(_gen_encoder(layout), layout.name, "encode")
        self.integrity = integrity
        if integrity is not None:
            self.counter_index = self.index[integrity.counter_signal]
            self.checksum_index = self.index[integrity.checksum_signal]
            self.fold = j1939.FOLDS[integrity.fold]
            cs = layout.signals[self.checksum_index]
            if not cs.little_endian:
                raise ValueError(f"{layout.name}: the checksum signal must be little-endian")
            self.checksum_shift = cs.shift
        else:
            self.checksum_shift = 0
            self.counter_index = self.checksum_index = -1
            self.fold = None

    @property
    def name(self) -> str:
        return self.layout.name

    def signal_names(self) -> list[str]:
        return [s.name for s in self.layout.signals]


class Codec:
    """Encode and decode every message of one DBC.

    >>> codec = Codec.load()                         # the shipped dbc/ecoshift.dbc
    >>> data = codec.encode("EEC1", {"EngSpeed": 1200.0})
    >>> codec.decode(0x0CF00400, data)["EngSpeed"]
    1200.0
    """

    def __init__(
        self,
        layouts: Sequence[MessageLayout],
        match: str = "pgn+sa",
        integrity: Mapping[str, IntegritySpec] | None = None,
    ):
        if match not in ("pgn+sa", "pgn", "id"):
            raise ValueError(f"match must be 'pgn+sa', 'pgn' or 'id', not {match!r}")
        self.match = match
        integrity = DEFAULT_INTEGRITY if integrity is None else integrity
        self.messages: dict[str, CompiledMessage] = {}
        self._exact: dict[tuple[int, bool], CompiledMessage] = {}
        self._j1939: dict[int, CompiledMessage] = {}
        for lay in layouts:
            spec = integrity.get(lay.name)
            if spec is not None and not all(
                n in {s.name for s in lay.signals}
                for n in (spec.counter_signal, spec.checksum_signal)
            ):
                spec = None
            cm = CompiledMessage(lay, spec)
            self.messages[lay.name] = cm
            if lay.j1939 and match != "id":
                key = (
                    lay.frame_id & j1939.PRIORITY_FREE_MASK
                    if match == "pgn+sa"
                    else j1939.pgn_key(lay.frame_id)
                )
                if key in self._j1939:
                    other = self._j1939[key].name
                    raise ValueError(f"{lay.name} and {other} have the same match key 0x{key:08X}")
                self._j1939[key] = cm
            else:
                self._exact[(lay.frame_id, lay.is_extended)] = cm
        self._sa_rule = match == "pgn+sa"
        self.stats = CodecStats(self.messages)
        self.last_reject: str | None = None

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        match: str = "pgn+sa",
        integrity: Mapping[str, IntegritySpec] | None = None,
        folds: Mapping[str, str] | None = None,
    ) -> Codec:
        """Compile a DBC file (default: the shipped one). ``folds`` overrides checksum folds,
        e.g. ``{"TSC1": "nibble"}`` for engines that use the XBR-style fold."""
        layouts, _ = compile_database(load_database(path))
        spec = dict(DEFAULT_INTEGRITY if integrity is None else integrity)
        for name, fold in (folds or {}).items():
            if fold not in j1939.FOLDS:
                raise ValueError(
                    f"unknown checksum fold {fold!r} for {name}; use {list(j1939.FOLDS)}"
                )
            spec[name] = IntegritySpec(**{**spec[name].__dict__, "fold": fold})
        return cls(layouts, match=match, integrity=spec)

    # --- lookup --------------------------------------------------------------------------------

    def lookup(self, can_id: int, is_extended: bool = True) -> CompiledMessage | None:
        """The message a received ID belongs to, by the codec's matching rule."""
        if is_extended and self._j1939:
            if self.match == "pgn+sa":
                cm = self._j1939.get(can_id & 0x03FFFFFF)
            else:
                cm = self._j1939.get(
                    (can_id & 0x03FFFF00)
                    if ((can_id >> 16) & 0xFF) >= 240
                    else (can_id & 0x03FF0000)
                )
            if cm is not None:
                return cm
        return self._exact.get((can_id, is_extended))

    def __getitem__(self, name: str) -> CompiledMessage:
        try:
            return self.messages[name]
        except KeyError:
            raise CodecError(f"no message {name!r} in the DBC") from None

    # --- decode --------------------------------------------------------------------------------

    def decode(
        self, can_id: int, data: bytes | bytearray, is_extended: bool = True
    ) -> Decoded | None:
        """Decode one frame; ``None`` (counted, reason in ``last_reject``) if it is not ours."""
        if self._sa_rule and is_extended:
            cm = self._j1939.get(can_id & 0x03FFFFFF) or self._exact.get((can_id, True))
        else:
            cm = self.lookup(can_id, is_extended)
        if cm is None:
            self.stats.unknown_ids[can_id] += 1
            self.last_reject = Reject.UNKNOWN_ID
            return None
        if len(data) != cm.length:
            self.stats.bad_length[cm.layout.name] += 1
            self.last_reject = Reject.BAD_LENGTH
            return None
        if cm.fold is not None and not self._integrity_ok(cm, can_id, data):
            return None
        cm.decoded_count += 1
        self.last_reject = None
        return Decoded(cm, cm.decode(data), data, can_id)

    def _integrity_ok(self, cm: CompiledMessage, can_id: int, data) -> bool:
        raw = cm.decode_raw(data)
        counter = raw[cm.counter_index]
        checksum = raw[cm.checksum_index]
        spec = cm.integrity
        if counter == 15 and checksum == 15 and spec.not_available_allowed:
            return True
        if counter >= spec.counter_modulo:
            self.stats.bad_counter[cm.layout.name] += 1
            self.last_reject = Reject.BAD_COUNTER
            return False
        if cm.fold(j1939.checksum_sum(can_id, data, counter)) != checksum:
            self.stats.bad_checksum[cm.layout.name] += 1
            self.last_reject = Reject.BAD_CHECKSUM
            return False
        return True

    # --- encode --------------------------------------------------------------------------------

    def encode(
        self,
        name: str,
        values: Mapping[str, float | None] | Sequence[float | None],
        counter: int | None = None,
    ) -> bytes:
        """Encode one message.

        ``values`` is a sequence in signal order (the fast path) or a mapping by signal name where
        missing signals are sent as not available. For messages with a counter and checksum, pass
        ``counter``: the checksum is computed over the frame and its DBC ID.
        """
        cm = self.messages.get(name) or self[name]
        if values.__class__ is dict or (
            values.__class__ not in (list, tuple) and isinstance(values, Mapping)
        ):
            unknown = set(values) - set(cm.index)
            if unknown:
                raise CodecError(f"{name}: unknown signal(s) {sorted(unknown)}")
            seq = [None] * len(cm.index)
            for k, v in values.items():
                seq[cm.index[k]] = v
            values = seq
        elif len(values) != len(cm.layout.signals):
            raise CodecError(f"{name}: {len(values)} values for {len(cm.index)} signals")
        if cm.fold is None:
            return cm.encode_values(values)
        if counter is None:
            raise CodecError(f"{name}: a message counter is required")
        values = list(values)
        values[cm.counter_index] = counter
        values[cm.checksum_index] = 0
        data = cm.encode_values(values)
        cs = cm.fold(j1939.checksum_sum(cm.frame_id, data, counter))
        return (int.from_bytes(data, "little") | (cs << cm.checksum_shift)).to_bytes(
            cm.length, "little"
        )
