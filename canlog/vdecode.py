"""Vectorised signal decoding from the DBC-compiled layouts (``controller.layout``).

Each signal is read through a zero-copy view of the few bytes that hold it (``<u2`` at byte 3,
``>u4`` at byte 0, ...), shifted and masked in that small dtype, classified with the J1939 rule
of :meth:`SignalLayout.status_of` and scaled exactly as cantools does: ``raw * scale + offset``
in the same IEEE operations for linear conversions, integer arithmetic for integer ones (cantools'
``IdentityConversion`` / ``LinearIntegerConversion``), so values are identical, not just close.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller import j1939
from controller.layout import MessageLayout, SignalLayout

_UINT = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}
_INT = {1: np.int8, 2: np.int16, 4: np.int32, 8: np.int64}
_INT_TYPES = [np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.uint64, np.int64]


def _is_integer(value: float) -> bool:
    """cantools' rule (``conversion._is_integer``): ints and integral floats."""
    return isinstance(value, int) or float(value).is_integer()


def _fits(dtype, lo: int, hi: int) -> bool:
    info = np.iinfo(dtype)
    return info.min <= lo and hi <= info.max


@dataclass(frozen=True)
class _Window:
    """Read ``width`` bytes from byte ``start`` (LE or BE), then ``>> offset & mask``."""

    start: int
    width: int
    offset: int
    big_endian: bool


class SignalDecoder:
    """Decode one signal from ``(n, row_width)`` uint8 payload rows."""

    def __init__(self, sig: SignalLayout, msg_length: int, row_width: int) -> None:
        self.sig = sig
        self.name = sig.name
        self.unit = sig.unit
        self.length = sig.length
        self.mask = (1 << sig.length) - 1
        self.window = _choose_window(sig, msg_length, row_width)
        scale, offset = sig.scale, sig.offset
        if sig.signed:
            raw_lo, raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
        else:
            raw_lo, raw_hi = 0, self.mask
        self.raw_range = (raw_lo, raw_hi)
        # cantools: Identity if scale == 1 and offset == 0, LinearInteger if both integral,
        # else Linear (float). Integer conversions give Python ints: keep them exact.
        self.integer = _is_integer(scale) and _is_integer(offset)
        self.int_scale = int(scale) if _is_integer(scale) else None
        self.dtype = np.dtype(np.float64)
        if self.integer:
            ends = (raw_lo * int(scale) + int(offset), raw_hi * int(scale) + int(offset))
            lo, hi = min(ends), max(ends)
            for t in _INT_TYPES:
                if _fits(t, lo, hi):
                    self.dtype = np.dtype(t)
                    break
            else:
                # beyond 64 bits (a 64-bit field with an offset): exact Python ints, slow path
                self.dtype = np.dtype(object)
        self.scale = scale
        self.offset = offset
        # Validity, exactly SignalLayout.status_of: named values first, then the range rule.
        self.j1939 = sig.j1939
        self.max_valid = sig.max_valid_raw
        self.force_valid = sorted(
            v
            for v, st in sig.choice_status.items()
            if st == j1939.Status.VALID and v > self.max_valid and v <= self.mask
        )
        self.force_invalid = sorted(
            v
            for v, st in sig.choice_status.items()
            if st != j1939.Status.VALID and v <= self.max_valid
        )
        # status names by raw value (fields under 8 bits) or by most significant byte, and
        # of the value-table entries with a status of their own: status_counts then only
        # counts (it classified every distinct value with Python calls before)
        self._small_bad: list[tuple[int, str]] = []
        self._top_names: list[str] = []
        self._named: dict[int, str] = {}
        if self.j1939 and sig.length < 8:
            for v in range(1 << sig.length):
                st = sig.status_of(v)
                if st != j1939.Status.VALID:
                    self._small_bad.append((v, st.name.lower()))
        elif self.j1939:
            shift = sig.length - 8
            self._top_names = [
                j1939.classify_raw(t << shift, sig.length).name.lower() for t in range(256)
            ]
            self._named = {
                v: st.name.lower()
                for v, st in sig.choice_status.items()
                if st != j1939.Status.VALID and v <= self.mask
            }

    # -- raw ---------------------------------------------------------------------------
    def raw(self, rows: np.ndarray) -> np.ndarray:
        """Unsigned raw values (smallest unsigned dtype that holds the window)."""
        w = self.window
        if w.width == 9:  # a 57..64-bit field that is not byte aligned: two reads
            lo = rows[:, w.start : w.start + 8].view("<u8").reshape(-1) >> np.uint64(w.offset)
            hi = rows[:, w.start + 8].astype(np.uint64) << np.uint64(64 - w.offset)
            return (lo | hi) & np.uint64(self.mask)
        dt = np.dtype(_UINT[w.width]).newbyteorder(">" if w.big_endian else "<")
        view = rows[:, w.start : w.start + w.width].view(dt).reshape(-1)
        utype = _UINT[w.width]
        if w.offset == 0 and self.length == 8 * w.width:
            return view.astype(utype, copy=False) if w.big_endian else view
        out = view >> utype(w.offset) if w.offset else view.astype(utype)
        if self.length < 8 * w.width:
            out &= utype(self.mask)
        return out

    def valid(self, raw: np.ndarray) -> np.ndarray | None:
        """Mask of values that are data (None: all are), the rule of ``status_of``."""
        if not self.j1939:
            return None
        ok = None
        if self.max_valid < self.mask:
            ok = raw <= raw.dtype.type(self.max_valid)
        for v in self.force_valid:
            ok = (raw == raw.dtype.type(v)) if ok is None else (ok | (raw == raw.dtype.type(v)))
        for v in self.force_invalid:
            bad = raw != raw.dtype.type(v)
            ok = bad if ok is None else (ok & bad)
        if ok is not None and ok.all():
            return None
        return ok

    def physical(self, raw: np.ndarray) -> np.ndarray:
        """``raw * scale + offset`` with cantools' types and operations (ints stay ints)."""
        if self.sig.signed:
            raw = _sign_extend(raw, self.length)
        if self.integer and self.dtype.kind == "O":
            scale, offset = int(self.scale), int(self.offset)
            return np.array([int(r) * scale + offset for r in raw.tolist()] or [], dtype=object)
        if self.integer:
            out = raw.astype(self.dtype)
            if self.int_scale != 1:
                out *= _scalar(self.dtype, self.int_scale)
            if int(self.offset) != 0:
                out += _scalar(self.dtype, int(self.offset))
            return out
        if isinstance(self.scale, int) and self.scale != 1:
            # Python: raw * int_scale is an exact int, converted to float when the offset is added
            lo, hi = self.raw_range
            prods = (lo * self.scale, hi * self.scale)
            if min(prods) >= -(2**63) and max(prods) < 2**63:
                out = (raw.astype(np.int64) * np.int64(self.scale)).astype(np.float64)
            else:
                out = np.array([float(int(r) * self.scale) for r in raw.tolist()], np.float64)
        else:
            out = raw.astype(np.float64)
            if self.scale != 1:
                out *= float(self.scale)
        if self.offset != 0:
            out += float(self.offset)
        return out

    def status_counts(self, raw: np.ndarray, valid: np.ndarray | None) -> dict[str, int]:
        """Counts of non-data values by status name, exactly ``status_of`` on each value.

        For 8+ bit fields the generic J1939 status depends only on the most significant byte,
        so one 256-bin count classifies every value; values the value table names with a
        status of their own are counted one by one (a few per signal).
        """
        if valid is None:
            return {}
        out: dict[str, int] = {}
        if self.length < 8:
            # one count over all values (no masking): the non-data values are known by value
            small = raw if raw.dtype.itemsize < 8 else raw.astype(np.intp)
            counts = np.bincount(small, minlength=1 << self.length)
            for v, name in self._small_bad:
                c = int(counts[v])
                if c:
                    out[name] = out.get(name, 0) + c
            return out
        bad = raw[~valid]
        if not bad.shape[0]:
            return {}
        shift = self.length - 8
        top = (bad >> bad.dtype.type(shift)) if shift else bad
        counts = np.bincount(top.astype(np.intp), minlength=256)
        for v, name in self._named.items():
            c = int(np.count_nonzero(bad == bad.dtype.type(v)))
            if c:
                out[name] = out.get(name, 0) + c
                counts[v >> shift] -= c
        names = self._top_names
        for t in np.flatnonzero(counts).tolist():
            name = names[t]
            out[name] = out.get(name, 0) + int(counts[t])
        return out


def _scalar(dtype: np.dtype, value: int):
    """``value`` as a numpy scalar of ``dtype``, wrapping modulo 2**bits for unsigned types."""
    bits = 8 * dtype.itemsize
    value &= (1 << bits) - 1
    if dtype.kind == "i" and value >= 1 << (bits - 1):
        value -= 1 << bits
    return dtype.type(value)


def _sign_extend(raw: np.ndarray, length: int) -> np.ndarray:
    itemsize = raw.dtype.itemsize
    signed = raw.astype(_INT[itemsize]) if raw.dtype.byteorder == ">" else raw.view(_INT[itemsize])
    if length == 8 * itemsize:
        return signed
    sign = _INT[itemsize](1 << (length - 1))
    return (signed ^ sign) - sign


def _choose_window(sig: SignalLayout, msg_length: int, row_width: int) -> _Window:
    """The smallest aligned-or-not byte window that holds the signal's bits."""
    length = sig.length
    if sig.little_endian:
        first = sig.shift // 8
        last = (sig.shift + length - 1) // 8
    else:
        first = msg_length - 1 - (sig.shift + length - 1) // 8
        last = msg_length - 1 - sig.shift // 8
    for width in (1, 2, 4, 8):
        if width < last - first + 1 or width > row_width:
            continue
        start = min(first, row_width - width)
        if sig.little_endian:
            offset = sig.shift - 8 * start
        else:
            offset = sig.shift + 8 * (start + width - msg_length)
        if offset >= 0 and offset + length <= 8 * width:
            return _Window(start, width, offset, not sig.little_endian)
    if sig.little_endian and first + 9 <= row_width:
        return _Window(first, 9, sig.shift - 8 * first, False)
    # big-endian 9-byte span: read it as little-endian bytes reversed is not worth a path;
    # the message decoder falls back to Python ints for it.
    return _Window(first, 0, 0, True)


class MessageDecoder:
    """All signals of one message; ``decode(rows)`` -> {signal: (values, valid-or-None)}."""

    def __init__(self, msg: MessageLayout) -> None:
        self.msg = msg
        self.name = msg.name
        self.row_width = max(8, msg.length + 8 if msg.length > 8 else 8)
        self.signals = [SignalDecoder(s, msg.length, self.row_width) for s in msg.signals]
        self.python_signals = [d for d in self.signals if d.window.width == 0]

    def rows(self, data: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Contiguous ``(len(idx), row_width)`` payloads of the frames ``idx``."""
        width = data.shape[1]
        if width == 8 and data.flags.c_contiguous:
            # one 8-byte item per frame: a 1-D gather, ~10x faster than 2-D fancy indexing
            got = data.view(np.uint64).reshape(-1)[idx].view(np.uint8).reshape(-1, 8)
        else:
            got = data[idx]
        if width == self.row_width:
            return got
        if width > self.row_width:
            return np.ascontiguousarray(got[:, : self.row_width])
        rows = np.zeros((idx.shape[0], self.row_width), np.uint8)
        rows[:, :width] = got
        return rows

    def decode(self, rows: np.ndarray, with_status: bool = True):
        """Decode payload rows. Returns ``(columns, status)``.

        ``columns``: {signal: (values, valid mask or None)}; ``status``: {signal: {status: n}}.
        """
        columns = {}
        status = {}
        for d in self.signals:
            if d.window.width == 0:
                raw = _python_raw(d, rows, self.msg.length)
            else:
                raw = d.raw(rows)
            valid = d.valid(raw)
            columns[d.name] = (d.physical(raw), valid)
            if with_status and valid is not None:
                status[d.name] = d.status_counts(raw, valid)
        return columns, status


def _python_raw(d: SignalDecoder, rows: np.ndarray, length: int) -> np.ndarray:
    """Slow exact path for big-endian fields spanning 9 bytes (never in J1939 DBCs)."""
    out = np.zeros(rows.shape[0], np.uint64)
    for i in range(rows.shape[0]):
        v = int.from_bytes(bytes(rows[i, :length]), "big")
        out[i] = (v >> d.sig.shift) & d.mask
    return out
