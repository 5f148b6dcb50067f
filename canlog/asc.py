"""Vector ASC logs, python-can ``ASCReader`` semantics, parsed a chunk at a time.

Frame lines of equal length whose spaces fall in the same columns as a template line share
one layout, so such a group is parsed with column operations (the common case: a logger writes
every frame the same way). Everything else -- header lines, CAN FD, error frames, decimal base,
odd lines -- goes through :func:`parse_line`, which follows python-can but reports a line that
starts like a frame and cannot be one (truncated, bad hex) instead of skipping or raising.

Timestamps are relative to the start of measurement, as python-can returns them by default;
``absolute=True`` adds the header's ``date`` (local time, as python-can's
``relative_timestamp=False``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from canlog.candump import _decimal, _hex_bytes
from canlog.frames import (
    KIND_DATA,
    KIND_ERROR,
    KIND_REMOTE,
    BadRecord,
    FrameBatch,
    FrameListBuilder,
    concat_batches,
)
from canlog.textscan import split_lines

_DLC2LEN = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64]
_HEADER_RE = re.compile(
    rb"(?im)^[ \t]*(date[ \t]+\w+[ \t]+[^\r\n]*|base[ \t]+(?:hex|dec)[^\r\n]*"
    rb"|begin[ \t]+triggerblock[ \t]+\w+[ \t]+[^\r\n]*)$"
)
_TS_RE = re.compile(r"^\d+\.\d+$")


@dataclass
class AscState:
    """What header lines set for the lines after them (carried across chunks in order)."""

    absolute: bool = False
    base: int = 16
    start_s: float = 0.0


@dataclass
class _Segment:
    text: bytes
    first_line: int
    base: int
    start_s: float


@dataclass
class Prepared:
    path: str
    segments: list[_Segment] = field(default_factory=list)
    nbytes: int = 0


def _datetime_to_timestamp(text: str) -> float:
    from can.io.asc import ASCReader

    return ASCReader._datetime_to_timestamp(text)


def prepare_chunk(buf: bytes, first_line: int, path: str, state: AscState) -> Prepared:
    """Split a chunk at header lines (``date``, ``base``, ``Begin Triggerblock``) in order."""
    prep = Prepared(path, nbytes=len(buf))
    pos = 0
    line = first_line
    for m in _HEADER_RE.finditer(buf):
        end = buf.find(b"\n", m.end())
        end = len(buf) if end < 0 else end + 1
        seg = buf[pos:end]
        prep.segments.append(_Segment(seg, line, state.base, state.start_s))
        line += seg.count(b"\n")
        pos = end
        text = m.group(1).decode("ascii", "replace").strip()
        low = text.lower()
        if low.startswith("base"):
            state.base = 10 if low.split()[1] == "dec" else 16
        elif low.startswith("date") or low.startswith("begin"):
            stamp = text.split(None, 2)[2] if low.startswith("date") else text.split(None, 3)[3]
            if state.absolute:
                try:
                    state.start_s = _datetime_to_timestamp(stamp)
                except ValueError:
                    pass  # python-can raises; the frames stay relative and the doc says so
            else:
                state.start_s = 0.0
    if pos < len(buf):
        prep.segments.append(_Segment(buf[pos:], line, state.base, state.start_s))
    return prep


def parse_prepared(prep: Prepared) -> FrameBatch:
    batches = [_parse_segment(s, prep.path) for s in prep.segments]
    out = concat_batches(batches)
    out.source_bytes = prep.nbytes
    return out


class LineError(ValueError):
    pass


def parse_line(line: str, base: int = 16):
    """One ASC line -> ``None`` (not a frame: header, comment, event) or a frame tuple
    ``(rel_timestamp_s, channel, can_id, is_extended, kind, data)``; LineError if it starts
    like a frame but cannot be one."""
    parts = line.split()
    if not parts or not _TS_RE.match(parts[0]):
        return None
    if len(parts) < 2:
        raise LineError("truncated: only a timestamp")
    ts = float(parts[0])
    if parts[1] == "CANFD":
        return _fd(parts, ts, base)
    if not parts[1].isdigit():
        return None
    channel = str(int(parts[1]) - 1)
    if len(parts) >= 3 and parts[2].lower().startswith("errorframe"):
        return ts, channel, 0, False, KIND_ERROR, b""
    if len(parts) < 4 or parts[3].lower() not in ("rx", "tx"):
        if len(parts) <= 4 and len(parts) >= 3 and _looks_like_id(parts[2]):
            raise LineError("truncated frame line")
        return None  # an event line python-can skips too (statistics, J1939TP, ...)
    can_id, ext = _parse_id(parts[2], base)
    if len(parts) < 6:
        if len(parts) == 5 and parts[4].lower() == "r":
            return ts, channel, can_id, ext, KIND_REMOTE, b""
        raise LineError("truncated frame line: no DLC")
    if parts[4].lower() == "r":
        return ts, channel, can_id, ext, KIND_REMOTE, b""
    if parts[4].lower() != "d":
        raise LineError(f"expected 'd' or 'r' before the DLC, found {parts[4]!r}")
    try:
        dlc = _DLC2LEN[int(parts[5], base)]
    except (ValueError, IndexError):
        raise LineError(f"bad DLC {parts[5]!r}") from None
    want = min(8, dlc)
    tokens = parts[6 : 6 + want]
    if len(tokens) < want:
        raise LineError(f"DLC {dlc} but only {len(tokens)} data bytes")
    return ts, channel, can_id, ext, KIND_DATA, _bytes(tokens, base)


def _fd(parts, ts, base):
    # CANFD <ch> <dir> <id> [<name>] <brs> <esi> <dlc> <len> <data...>
    try:
        channel = str(int(parts[2]) - 1)
        can_id, ext = _parse_id(parts[4], base)
        rest = parts[5:]
        if not rest[0].isdigit():
            rest = rest[1:]
        _brs, _esi, _dlc, data_len = rest[0], rest[1], rest[2], int(rest[3])
    except (ValueError, IndexError):
        raise LineError("bad CANFD line") from None
    if data_len == 0:
        return ts, channel, can_id, ext, KIND_REMOTE, b""
    tokens = rest[4 : 4 + data_len]
    if len(tokens) < data_len:
        raise LineError(f"data length {data_len} but only {len(tokens)} data bytes")
    return ts, channel, can_id, ext, KIND_DATA, _bytes(tokens, base)


def _looks_like_id(tok: str) -> bool:
    t = tok[:-1] if tok[-1:] in "xX" else tok
    return bool(t) and all(c in "0123456789abcdefABCDEF" for c in t)


def _parse_id(tok: str, base: int) -> tuple[int, bool]:
    ext = tok[-1:] in ("x", "X")
    try:
        return int(tok[:-1] if ext else tok, base), ext
    except ValueError:
        raise LineError(f"bad CAN ID {tok!r}") from None


def _bytes(tokens, base: int) -> bytes:
    try:
        values = [int(t, base) for t in tokens]
        return bytes(values)
    except ValueError:
        raise LineError(f"bad data bytes {' '.join(tokens)!r}") from None


def _parse_segment(seg: _Segment, path: str) -> FrameBatch:
    text = np.frombuffer(seg.text, np.uint8)
    starts, ends = split_lines(text)
    n = starts.shape[0]
    done = np.zeros(n, bool)
    ts = np.zeros(n, np.float64)
    ids = np.zeros(n, np.uint32)
    ext = np.zeros(n, bool)
    dlen = np.zeros(n, np.uint8)
    chan = np.zeros(n, np.uint16)
    data = np.zeros((n, 8), np.uint8)
    channels: list[str] = []
    if n and seg.base == 16:
        lengths = ends - starts
        cand = (
            (lengths >= 20) & (lengths <= 160) & (text[np.minimum(ends - 1, len(text) - 1)] != 58)
        )
        counts = np.bincount(lengths[cand]) if cand.any() else np.zeros(0, np.int64)
        for length in np.flatnonzero(counts >= 8).tolist():
            rows = np.flatnonzero(cand & (lengths == length))
            block = _gather_rows(text, starts[rows], length)
            todo = np.ones(rows.shape[0], bool)
            for _attempt in range(3):
                if not todo.any():
                    break
                sub = np.flatnonzero(todo)
                ok, fields = _parse_block(block[sub], channels)
                if fields is None:
                    break
                got = sub[ok]
                r = rows[got]
                f_ts, f_id, f_ext, f_len, f_chan, f_data = fields
                ts[r] = f_ts[ok]
                ids[r] = f_id[ok]
                ext[r] = f_ext
                dlen[r] = f_len
                chan[r] = f_chan[ok]
                data[r, :f_len] = f_data[ok]
                done[r] = True
                todo[got] = False
                if ok.all() or ok.sum() * 2 < sub.shape[0]:
                    break
    ts += seg.start_s
    kind = np.zeros(n, np.uint8)
    bad: list[BadRecord] = []
    skipped = 0
    slow = np.flatnonzero(~done)
    keep = done.copy()
    if slow.shape[0]:
        builder = FrameListBuilder()
        raw = seg.text
        for r in slow.tolist():
            line = raw[starts[r] : ends[r]].decode("latin-1")
            try:
                got = parse_line(line, seg.base)
            except LineError as exc:
                bad.append(BadRecord(path, seg.first_line + r, None, str(exc), line.strip()[:120]))
                continue
            if got is None:
                skipped += 1
                continue
            t, ch, cid, e, k, payload = got
            builder.add(t + seg.start_s, cid, e, payload, k, ch, pos=r)
        if len(builder):
            codes = {c: i for i, c in enumerate(channels)}
            sb = builder.build(codes)
            channels = sb.channels
            pos = np.asarray(builder.pos, np.int64)
            if sb.width > 8:
                wide = np.zeros((n, sb.width), np.uint8)
                wide[:, :8] = data
                data = wide
            ts[pos], ids[pos], ext[pos], dlen[pos] = (
                sb.timestamp_s,
                sb.can_id,
                sb.is_extended,
                sb.length,
            )
            kind[pos], chan[pos], data[pos] = sb.kind, sb.channel, sb.data
            keep[pos] = True
    sel = np.flatnonzero(keep)
    return FrameBatch(
        timestamp_s=ts[sel],
        can_id=ids[sel],
        is_extended=ext[sel],
        length=dlen[sel],
        data=data[sel],
        kind=kind[sel],
        channel=chan[sel],
        channels=channels,
        bad=bad,
        records=n,
        skipped_records=skipped,
        source_bytes=len(seg.text),
    )


def _gather_rows(text: np.ndarray, starts: np.ndarray, width: int) -> np.ndarray:
    from canlog.candump import _gather_rows as gather

    return gather(text, starts, width)


def _parse_block(block: np.ndarray, channels: list[str]):
    """Parse equal-length lines that have the template's space pattern.

    Returns (ok mask, fields) or (mask, None) when no template line is a classic data frame.
    """
    m, _length = block.shape
    template = None
    for i in range(min(m, 4)):
        row = bytes(block[i]).decode("latin-1")
        try:
            got = parse_line(row)
        except LineError:
            continue
        if got is not None and got[4] == KIND_DATA and "CANFD" not in row:
            template = row
            break
    if template is None:
        return np.zeros(m, bool), None
    spans = [(mt.start(), mt.end()) for mt in re.finditer(r"\S+", template)]
    if len(spans) < 6:
        return np.zeros(m, bool), None
    tok = [template[a:b] for a, b in spans]
    dlc = _DLC2LEN[int(tok[5], 16)]
    want = min(8, dlc)
    if any(len(t) != 2 for t in tok[6 : 6 + want]):
        return np.zeros(m, bool), None
    space = np.frombuffer(template.encode("latin-1"), np.uint8) == 32
    is_space = block == 32
    if (is_space == space).all():
        ok = np.ones(m, bool)
    else:
        ok = (is_space == space).all(axis=1)
    # timestamp
    a, b = spans[0]
    dot = template.index(".", a)
    ipart, ok_i = _decimal(block[:, a:dot])
    fpart, ok_f = _decimal(block[:, dot + 1 : b])
    frac = b - dot - 1
    whole = ipart * (10**frac) + fpart
    ok &= ok_i & ok_f & (block[:, dot] == 46) & (whole < 2**53)
    stamp = whole / float(10**frac)
    # channel (decimal) -> python-can channel = number - 1
    a, b = spans[1]
    chnum, ok_c = _decimal(block[:, a:b])
    ok &= ok_c
    chan_codes = np.zeros(m, np.uint16)
    names = {name: i for i, name in enumerate(channels)}
    for value in np.unique(chnum[ok]).tolist():
        chan_codes[chnum == value] = names.setdefault(str(value - 1), len(names))
    channels[:] = [""] * len(names)
    for name, code in names.items():
        channels[code] = name
    # ID
    a, b = spans[2]
    is_ext = tok[2][-1] in "xX"
    if is_ext:
        ok &= (block[:, b - 1] | np.uint8(32)) == 120
        b -= 1
    digits = b - a
    if digits > 8:
        return np.zeros(m, bool), None
    padded = np.full((m, 8), 48, np.uint8)
    padded[:, 8 - digits :] = block[:, a:b]
    idb, ok_id = _hex_bytes(padded)
    ok &= ok_id
    can_id = idb.view(">u4").reshape(m).astype(np.uint32)
    # direction, 'd', DLC
    a, b = spans[3]
    d = block[:, a : a + 2] | np.uint8(32)
    ok &= ((d[:, 0] == 114) | (d[:, 0] == 116)) & (d[:, 1] == 120)
    ok &= (block[:, spans[4][0]] | np.uint8(32)) == 100
    a, b = spans[5]
    tmpl_dlc = np.frombuffer(tok[5].encode(), np.uint8)
    ok &= (block[:, a:b] == tmpl_dlc).all(axis=1)
    payload = np.zeros((m, 8), np.uint8)
    if want:
        cols = np.stack([block[:, s : s + 2] for s, _ in spans[6 : 6 + want]], axis=1)
        vals, ok_d = _hex_bytes(np.ascontiguousarray(cols.reshape(m, 2 * want)))
        ok &= ok_d
        payload[:, :want] = vals
    return ok, (stamp, can_id, is_ext, want, chan_codes, payload)
