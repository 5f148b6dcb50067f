"""candump ``-L`` log files (``(ts) iface ID#DATA``), parsed a whole chunk at a time.

The fast path handles the shapes candump and python-can write: ``(seconds.fraction)``, one
interface name, a 3- or 8-digit hex ID, ``#``, 0-8 data bytes as hex, and python-can's optional
trailing `` R``/`` T``. Every other line (CAN FD ``##``, remote frames, odd spacing, garbage)
goes through :func:`parse_line`, a per-line parser with python-can's ``CanutilsLogReader``
semantics that names what is wrong with a bad line instead of raising.
"""

from __future__ import annotations

import numpy as np

from canlog import cparse
from canlog.frames import (
    KIND_DATA,
    KIND_ERROR,
    KIND_REMOTE,
    BadBlock,
    BadRecord,
    FrameBatch,
    FrameListBuilder,
)
from canlog.textscan import split_lines

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
_FD_LENGTHS = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64}


class LineError(ValueError):
    """A candump line that is not a frame; the message says which part is wrong."""


def parse_line(line: str) -> tuple[float, str, int, bool, int, bytes]:
    """Parse one candump line: (timestamp_s, channel, can_id, is_extended, kind, data).

    Raises :class:`LineError` naming the problem. Mirrors python-can's ``CanutilsLogReader``:
    the ID is extended when it has more than 3 hex digits, ``R`` after ``#`` is a remote frame.
    """
    parts = line.split()
    if len(parts) == 4 and parts[3].lower() in ("r", "t"):
        parts = parts[:3]
    if len(parts) != 3:
        raise LineError(f"expected '(timestamp) interface ID#DATA', got {len(parts)} fields")
    ts_text, channel, frame = parts
    if not (ts_text.startswith("(") and ts_text.endswith(")")):
        raise LineError(f"timestamp {ts_text!r} is not in parentheses")
    try:
        ts = float(ts_text[1:-1])
    except ValueError:
        raise LineError(f"bad timestamp {ts_text!r}") from None
    if ts != ts or ts in (float("inf"), float("-inf")):
        raise LineError(f"bad timestamp {ts_text!r}")
    if "#" not in frame:
        raise LineError(f"frame {frame!r} has no '#'")
    id_text, payload = frame.split("#", 1)
    if not id_text or len(id_text) > 8:
        raise LineError(f"bad CAN ID {id_text!r}")
    try:
        can_id = int(id_text, 16)
    except ValueError:
        raise LineError(f"bad CAN ID {id_text!r}") from None
    ext = len(id_text) > 3
    kind = KIND_DATA
    if payload.startswith("#"):  # CAN FD: ##<flags><data>
        if len(payload) < 2 or payload[1] not in "0123456789abcdefABCDEF":
            raise LineError(f"bad CAN FD flags in {frame!r}")
        payload = payload[2:]
    if payload[:1] in ("R", "r"):
        kind = KIND_REMOTE
        rest = payload[1:]
        if rest and not rest.isdigit():
            raise LineError(f"bad remote-frame DLC {rest!r}")
        data = b""
    else:
        if len(payload) % 2:
            raise LineError(f"odd number of hex digits in data {payload!r}")
        try:
            data = bytes.fromhex(payload)
        except ValueError:
            raise LineError(f"data {payload!r} is not hex") from None
        if len(data) not in _FD_LENGTHS:
            raise LineError(f"{len(data)} data bytes is not a CAN or CAN FD length")
    if can_id & CAN_ERR_FLAG and ext:
        kind = KIND_ERROR
    return ts, channel, can_id & CAN_EFF_MASK, ext, kind, data


def _slow_lines(
    text: bytes, starts, ends, rows, path: str, first_line: int, out: FrameListBuilder, bad: list
) -> int:
    """Parse the given lines one by one; returns how many were blank (skipped)."""
    blank = 0
    for r in rows.tolist():
        raw = text[starts[r] : ends[r]]
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            bad.append(BadRecord(path, first_line + r, None, "not ASCII text", _show(raw)))
            continue
        if not line.strip():
            blank += 1
            continue
        try:
            ts, chan, can_id, ext, kind, data = parse_line(line)
        except LineError as exc:
            bad.append(BadRecord(path, first_line + r, None, str(exc), _show(raw)))
            continue
        out.add(ts, can_id, ext, data, kind, chan, pos=r)
    return blank


def _show(raw: bytes, limit: int = 120) -> str:
    text = raw.decode("ascii", "replace")
    return text if len(text) <= limit else text[:limit] + "..."


def parse_chunk(buf: bytes, path: str = "<log>", first_line: int = 1) -> FrameBatch:
    """Parse a chunk of whole candump lines (``first_line`` = line number of its first line).

    Lines are grouped by (length, offset of ``#``); inside a group every field sits at the same
    column, so a group is one 2-D block parsed with column operations. Lines that do not fit
    their group's template go to :func:`parse_line` one by one.

    First, though, the C kernel of :mod:`canlog.cparse` (when it is available) parses the
    plain lines; a chunk of only such lines is done there, otherwise the groups it parsed
    whole are kept and the rest goes the way described, so the result is the same either way.
    """
    text = np.frombuffer(buf, np.uint8)
    pre = cparse.parse(text) if text.shape[0] else None
    if pre is not None and pre.rejected == 0:
        return cparse.whole_batch(pre, len(buf))
    uniform = _uniform_parse(text)
    if uniform is not None:
        uniform.source_bytes = len(buf)
        return uniform
    starts, ends = split_lines(text)
    nlines = starts.shape[0]
    if pre is not None and pre.nlines == nlines:
        # the C kernel's columns (zeros on the lines it left): the groups it parsed whole
        # are taken as they are, the others are parsed below as without it
        out = _Columns(nlines, allocate=False)
        out.ts, out.ids, out.ext, out.dlen = pre.ts, pre.ids, pre.ext, pre.dlen
        out.kind, out.chan, out.data = pre.kind, pre.chan, pre.data
    else:
        pre = None
        out = _Columns(nlines)
    fast = np.zeros(nlines, bool)
    bulk_bad = np.zeros(nlines, bool)
    bad_blocks: list[BadBlock] = []
    channels: list[str] = []
    if nlines:
        lengths = ends - starts
        hp = np.flatnonzero(text == 35)
        if hp.shape[0] == nlines and ((hp > starts) & (hp < ends)).all():
            hash_off = hp - starts
            cand = np.ones(nlines, bool)
        else:
            hash_off = np.zeros(nlines, np.int64)
            cand = np.zeros(nlines, bool)
            if hp.shape[0]:
                line_of = np.minimum(np.searchsorted(ends, hp), nlines - 1)
                counts = np.bincount(line_of, minlength=nlines)
                first = np.minimum(np.searchsorted(line_of, np.arange(nlines)), hp.shape[0] - 1)
                one = counts == 1
                hash_off[one] = hp[first[one]] - starts[one]
                cand = one & (hash_off > 0) & (hash_off < lengths)
        cand &= (lengths >= 12) & (lengths <= _MAX_FAST_LEN)
        if cand.any():
            key = lengths * 128 + hash_off
            counts = np.bincount(key[cand])
            for k in np.flatnonzero(counts).tolist():
                rows = np.flatnonzero(cand & (key == k))
                if pre is not None:
                    done = cparse.adopt_group(pre, rows, channels)
                    if done is not None:
                        fast[done] = True
                        continue
                length, h = divmod(k, 128)
                block = _gather_rows(text, starts[rows], length)
                ok = _parse_block(block, h, out, rows, channels)
                fast[rows[ok]] = True
                if not ok.any() and rows.shape[0] > 8:
                    got = _bad_length_rows(block, h)
                    if got is not None:
                        bad_ok, reason = got
                        sel = rows[bad_ok]
                        bulk_bad[sel] = True
                        shown = block[np.flatnonzero(bad_ok)[:_BULK_TEXTS]]
                        bad_blocks.append(
                            BadBlock(
                                path,
                                sel + first_line,
                                reason,
                                [_show(bytes(r)) for r in shown],
                            )
                        )
    slow = np.flatnonzero(~(fast | bulk_bad))
    bad: list[BadRecord] = []
    blank = 0
    keep = fast
    data = out.data
    if slow.shape[0]:
        builder = FrameListBuilder()
        blank = _slow_lines(bytes(buf), starts, ends, slow, path, first_line, builder, bad)
        if len(builder):
            codes = {c: i for i, c in enumerate(channels)}
            sb = builder.build(codes)
            channels = sb.channels
            pos = np.asarray(builder.pos, np.int64)
            if sb.width > 8:  # CAN FD frames longer than 8 bytes: widen the chunk (rare)
                data = np.zeros((nlines, sb.width), np.uint8)
                data[:, :8] = out.data
            out.ts[pos] = sb.timestamp_s
            out.ids[pos] = sb.can_id
            out.ext[pos] = sb.is_extended
            out.dlen[pos] = sb.length
            out.kind[pos] = sb.kind
            out.chan[pos] = sb.channel
            data[pos] = sb.data
            keep = fast.copy()
            keep[pos] = True
    cols = [out.ts, out.ids, out.ext, out.dlen, out.kind, out.chan, data]
    if not keep.all():
        sel = np.flatnonzero(keep)
        cols = [c[sel] for c in cols]
    return FrameBatch(
        timestamp_s=cols[0],
        can_id=cols[1],
        is_extended=cols[2],
        length=cols[3],
        data=cols[6],
        kind=cols[4],
        channel=cols[5],
        channels=channels,
        bad=bad,
        bad_blocks=bad_blocks,
        records=nlines,
        skipped_records=blank,
        source_bytes=len(buf),
    )


_MAX_FAST_LEN = 300
#: Excerpts kept per bulk group of bad lines (the summary keeps 200 in all).
_BULK_TEXTS = 200
_BAD_LENGTH = "data bytes is not a CAN or CAN FD length"


def _bad_length_rows(block: np.ndarray, h: int) -> tuple[np.ndarray, str] | None:
    """Lines shaped like candump frames whose payload has a length no CAN frame has.

    A whole group of such lines (same length, ``#`` at the same column: 39-byte payloads on a
    classic-CAN log, say) is one bad-record kind. Every field but the payload is validated
    with the block parser on the line with its payload cut out, the payload as hex; the rows
    that pass are exactly the lines :func:`parse_line` rejects with this reason.
    """
    try:
        row = bytes(block[0]).decode("ascii")
        parse_line(row)
        return None
    except UnicodeDecodeError:
        return None
    except LineError as exc:
        reason = str(exc)
    if not reason.endswith(_BAD_LENGTH):
        return None
    suffix = 2 if row[-2:].lower() in (" r", " t") else 0
    nchars = len(row) - suffix - h - 1
    if nchars <= 0 or nchars % 2:
        return None
    m = block.shape[0]
    probe = np.empty((m, h + 1 + suffix), np.uint8)
    probe[:, : h + 1] = block[:, : h + 1]
    if suffix:
        probe[:, h + 1 :] = block[:, block.shape[1] - suffix :]
    ok = _parse_block(probe, h, _Columns(m, allocate=False), None, [])
    _, ok_data = _hex_bytes(np.ascontiguousarray(block[:, h + 1 : h + 1 + nchars]))
    return ok & ok_data, reason


def _uniform_parse(text: np.ndarray) -> FrameBatch | None:
    """The common case: every line has the same length and layout (one frame shape).

    Checked with strided reads only (newline at every stride, ``#`` at the same column);
    the block parser then validates every column of every line, so a chunk that only looked
    uniform fails there and is parsed by the general path instead.
    """
    n_bytes = text.shape[0]
    if n_bytes < 16:
        return None
    first_nl = int(np.argmax(text[:256] == 10)) if (text[:256] == 10).any() else -1
    if first_nl < 12 or text[first_nl - 1] == 13:
        return None
    stride = first_nl + 1
    if n_bytes % stride:
        return None
    n = n_bytes // stride
    lines = text.reshape(n, stride)
    if not (lines[:, -1] == 10).all():
        return None
    h = int(np.argmax(lines[0] == 35))
    if h == 0 or not (lines[:, h] == 35).all():
        return None
    out = _Columns(n, allocate=False)
    channels: list[str] = []
    ok = _parse_block(lines[:, :-1], h, out, None, channels)
    if not ok.all():
        return None
    return FrameBatch(
        timestamp_s=out.ts,
        can_id=out.ids,
        is_extended=out.ext,
        length=out.dlen,
        data=out.data,
        kind=out.kind,
        channel=out.chan,
        channels=channels,
        records=n,
    )


class _Columns:
    """Output arrays of a chunk, one entry per line (filled by the block and slow parsers).

    ``_Columns(n, allocate=False)``: for a block parsed whole, which sets the arrays itself.
    """

    def __init__(self, n: int, allocate: bool = True) -> None:
        if not allocate:
            return
        self.ts = np.zeros(n, np.float64)
        self.ids = np.zeros(n, np.uint32)
        self.ext = np.zeros(n, bool)
        self.dlen = np.zeros(n, np.uint8)
        self.kind = np.zeros(n, np.uint8)
        self.chan = np.zeros(n, np.uint16)
        self.data = np.zeros((n, 8), np.uint8)


def _gather_rows(text: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    """``(len(starts), width)`` copy of the lines (one memcpy per line, via a void view)."""
    padded = text
    if starts.shape[0] and int(starts[-1]) + width > text.shape[0]:
        padded = np.concatenate([text, np.zeros(width, np.uint8)])
    view = np.ndarray(
        shape=(padded.shape[0] - width + 1,),
        dtype=np.dtype((np.void, width)),
        buffer=padded,
        strides=(1,),
    )
    return view[starts].view(np.uint8).reshape(starts.shape[0], width)


def _pair_luts() -> tuple[np.ndarray, np.ndarray]:
    """65536-entry tables: two ASCII characters (little-endian uint16) -> hex byte / 0..99."""
    hex_lut = np.full(65536, 0xFFFF, np.uint16)
    dec_lut = np.full(65536, 0xFFFF, np.uint16)
    digits = b"0123456789abcdefABCDEF"
    for hi in digits:
        for lo in digits:
            hex_lut[hi | (lo << 8)] = int(chr(hi) + chr(lo), 16)
    for hi in b"0123456789":
        for lo in b"0123456789":
            dec_lut[hi | (lo << 8)] = (hi - 48) * 10 + (lo - 48)
    return hex_lut, dec_lut


_HEX_PAIRS, _DEC_PAIRS = _pair_luts()


def _hex_bytes(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(n, 2k)`` hex characters -> ``(n, k)`` bytes and a per-row ok flag."""
    vals = np.take(_HEX_PAIRS, c.view("<u2"))  # np.take: ~1.7x faster than LUT[idx] here
    if vals.shape[1] and vals.max() > 255:  # one reduction; the per-row mask only when needed
        ok = ~(vals > 255).any(axis=1)
    else:
        ok = np.ones(c.shape[0], bool)
    return vals.astype(np.uint8), ok


def _decimal_long(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`_decimal`, faster for Unix-time seconds (>= 9 digits).

    The leading 8 digits of a log's timestamps are the same on almost every line of a chunk:
    compare them as one uint64 against the first row's and parse only the rest; rows with a
    different prefix are parsed in full.
    """
    n, k = c.shape
    if k < 9 or n == 0:
        return _decimal(c)
    head = c[:, :8].view("<u8").reshape(n)
    same = head == head[0]
    prefix, ok0 = _decimal(c[:1, :8])
    rest, ok = _decimal(c[:, 8:])
    out = rest + int(prefix[0]) * 10 ** (k - 8)
    ok &= bool(ok0[0])
    if not same.all():
        rows = np.flatnonzero(~same)
        full, ok_full = _decimal(c[rows])
        out[rows] = full
        ok[rows] = ok_full
    return out, ok


def _decimal(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(n, k)`` decimal digits -> int64 and a per-row ok flag (two digits per table look-up).

    The pairs are combined from a transposed copy: each step then reads one contiguous
    column instead of a strided one (the strided reads were most of the time).
    """
    n, k = c.shape
    ok = np.ones(n, bool)
    acc = None
    if k % 2:
        d = c[:, 0] - np.uint8(48)
        ok &= d < 10
        acc = d.astype(np.int64)
        c = c[:, 1:]
    if c.shape[1]:
        vals = np.take(_DEC_PAIRS, c.view("<u2"))
        if vals.max(initial=0) > 99:
            ok &= ~(vals > 99).any(axis=1)
        for col in np.ascontiguousarray(vals.T):
            if acc is None:
                acc = col.astype(np.int64)
            else:
                acc *= 100
                acc += col
    return (np.zeros(n, np.int64) if acc is None else acc), ok


def _parse_block(block: np.ndarray, h: int, out: _Columns, rows, channels: list[str]):
    """Parse lines of equal length with ``#`` at column ``h``; returns the ok mask.

    The first line that :func:`parse_line` accepts is the template: the columns of ``(``,
    ``.``, ``)``, the interface, the ID and the data. Every line is then checked against it
    column by column; lines that differ are left to the slow path.
    """
    m, length = block.shape
    ok = np.zeros(m, bool)
    template = None
    for i in range(min(m, 4)):
        try:
            row = bytes(block[i]).decode("ascii")
            parse_line(row)
        except (LineError, UnicodeDecodeError):
            continue
        template = row
        break
    if template is None:
        return ok
    close = template.find(")")
    dot = template.rfind(".", 0, close)
    if close < 3 or dot < 2 or template[close + 1] != " ":
        return ok
    if template[h - 4] == " ":
        id_start = h - 3
    elif h >= 9 and template[h - 9] == " ":
        id_start = h - 8
    else:
        return ok
    if_start = close + 2
    if_len = id_start - 1 - if_start
    payload = template[h + 1 :]
    suffix = 2 if payload[-2:].lower() in (" r", " t") else 0
    nchars = len(payload) - suffix
    frac_digits = close - dot - 1
    if (
        if_len < 1
        or " " in template[if_start : if_start + if_len]
        or nchars % 2
        or nchars > 16
        or payload[:1] in ("R", "r", "#")
        or dot - 1 + frac_digits > 18
    ):
        return ok
    b = block
    ok = (b[:, 0] == 40) & (b[:, close] == 41) & (b[:, close + 1] == 32) & (b[:, dot] == 46)
    ok &= b[:, id_start - 1] == 32
    if suffix:
        last = b[:, length - 1] | np.uint8(32)
        ok &= (b[:, length - 2] == 32) & ((last == 114) | (last == 116))
    # timestamp
    ipart, ok_i = _decimal_long(b[:, 1:dot])
    fpart, ok_f = _decimal(b[:, dot + 1 : close])
    whole = ipart * (10**frac_digits) + fpart
    ok &= ok_i & ok_f
    if whole.max(initial=0) >= 2**53:
        ok &= whole < 2**53
    # exact integer / exact power of ten == the correctly rounded float(text)
    stamp = whole / float(10**frac_digits)
    # ID
    ext = id_start == h - 8
    if ext:
        idb, ok_id = _hex_bytes(b[:, id_start:h])
        can_id = idb.view(">u4").reshape(m).astype(np.uint32)
    else:  # 3 digits: one pair and a single nibble
        pair, ok_id = _hex_bytes(b[:, id_start + 1 : h])
        lo = _HEX_PAIRS[b[:, id_start].astype(np.uint16) | np.uint16(48 << 8)]  # "X0"
        ok_id &= lo <= 255
        can_id = ((lo.astype(np.uint32) >> 4) << 8) | pair[:, 0]
    ok &= ok_id
    # data
    if nchars:
        data, ok_d = _hex_bytes(b[:, h + 1 : h + 1 + nchars])
        ok &= ok_d
    # interface
    ifc = b[:, if_start : id_start - 1]
    tmpl_if = np.frombuffer(template[if_start : id_start - 1].encode(), np.uint8)
    if if_len <= 8 and if_start + 8 <= length:
        # one uint64 per row (an unaligned strided read), masked to the name's bytes: ~20x
        # faster than comparing byte columns and reducing each row
        keep = np.uint64((1 << (8 * if_len)) - 1)
        words = b[:, if_start : if_start + 8].view("<u8").reshape(m) & keep
        same = words == np.uint64(int.from_bytes(tmpl_if.tobytes(), "little"))
    else:
        same = (ifc == tmpl_if).all(axis=1)
    codes = np.zeros(m, np.uint16)
    names = {name: i for i, name in enumerate(channels)}
    code0 = names.setdefault(template[if_start : id_start - 1], len(names))
    codes[:] = code0
    if not same.all():
        todo = ok & ~same
        while todo.any():
            i = int(np.argmax(todo))
            name_b = ifc[i]
            sel = todo & (ifc == name_b).all(axis=1)
            todo &= ~sel
            if (name_b == 32).any() or (name_b == 9).any():
                ok &= ~sel
                continue
            codes[sel] = names.setdefault(bytes(name_b).decode("ascii", "replace"), len(names))
    channels[:] = [""] * len(names)
    for name, code in names.items():
        channels[code] = name
    kind = np.zeros(m, np.uint8)
    if ext:
        kind[(can_id & np.uint32(CAN_ERR_FLAG)) != 0] = KIND_ERROR
        can_id &= np.uint32(CAN_EFF_MASK)
    if rows is None:  # the whole block: the arrays themselves, no copy
        out.ts = stamp
        out.ids = can_id
        out.ext = np.full(m, ext)
        out.dlen = np.full(m, nchars // 2, np.uint8)
        out.kind = kind
        out.chan = codes
        if nchars == 16:
            out.data = data
        else:
            out.data = np.zeros((m, 8), np.uint8)
            if nchars:
                out.data[:, : nchars // 2] = data
    else:
        out.ts[rows] = stamp
        out.ids[rows] = can_id
        out.ext[rows] = ext
        out.dlen[rows] = nchars // 2
        out.kind[rows] = kind
        out.chan[rows] = codes
        if nchars:
            out.data[rows, : nchars // 2] = data
    return ok
