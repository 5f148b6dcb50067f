"""Vector BLF files: log containers are inflated with zlib, then CAN objects read with numpy.

Same semantics as python-can's ``BLFReader`` (timestamps ``ticks / 1e9`` or ``/ 1e5`` plus the
header's start time, channel = BLF channel - 1, ``data[:dlc]``), but the objects of a whole run
of containers are located and unpacked as arrays instead of one ``struct.unpack`` per frame.
Corrupt containers, broken object chains and a truncated end are reported with their byte
offset and skipped, not raised.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from typing import BinaryIO

import numpy as np

from canlog.frames import (
    KIND_DATA,
    KIND_ERROR,
    KIND_REMOTE,
    BadRecord,
    FrameBatch,
    FrameListBuilder,
    concat_batches,
)

FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
OBJ_BASE = struct.Struct("<4sHHLL")
CONTAINER = struct.Struct("<H6xL4x")
CAN_MESSAGE, LOG_CONTAINER, CAN_ERROR_EXT, CAN_MESSAGE2 = 1, 10, 73, 86
CAN_FD_MESSAGE, CAN_FD_MESSAGE_64 = 100, 101
REMOTE_FLAG = 0x80
CAN_MSG_EXT = 0x80000000

_CAN_V1 = np.dtype(
    [
        ("sig", "S4"),
        ("hsize", "<u2"),
        ("hver", "<u2"),
        ("osize", "<u4"),
        ("otype", "<u4"),
        ("flags", "<u4"),
        ("client", "<u2"),
        ("objver", "<u2"),
        ("ts", "<u8"),
        ("channel", "<u2"),
        ("cflags", "u1"),
        ("dlc", "u1"),
        ("id", "<u4"),
        ("data", "u1", (8,)),
    ]
)
_CAN_V2 = np.dtype(
    [
        ("head", "V16"),
        ("flags", "<u4"),
        ("tstatus", "u1"),
        ("pad", "u1"),
        ("objver", "<u2"),
        ("ts", "<u8"),
        ("orig", "<u8"),
        ("channel", "<u2"),
        ("cflags", "u1"),
        ("dlc", "u1"),
        ("id", "<u4"),
        ("data", "u1", (8,)),
    ]
)
assert _CAN_V1.itemsize == 48 and _CAN_V2.itemsize == 56


def systemtime_to_timestamp(st: tuple) -> float:
    """python-can's conversion of the header SYSTEMTIME (UTC) to a Unix timestamp."""
    import datetime

    try:
        t = datetime.datetime(
            st[0], st[1], st[3], st[4], st[5], st[6], st[7] * 1000, tzinfo=datetime.timezone.utc
        )
        return t.timestamp()
    except ValueError:
        return 0


class BLFFormatError(ValueError):
    """The file is not a BLF file at all (bad header)."""


def _gather(stream: np.ndarray, pos: np.ndarray, width: int) -> np.ndarray:
    view = np.ndarray(
        shape=(stream.shape[0] - width + 1,),
        dtype=np.dtype((np.void, width)),
        buffer=stream,
        strides=(1,),
    )
    return view[pos]


class BLFStream:
    """Reads one BLF file as FrameBatches of about ``chunk_bytes`` of inflated objects."""

    def __init__(self, fh: BinaryIO, path: str, chunk_bytes: int = 16 << 20) -> None:
        self.fh = fh
        self.path = path
        self.chunk_bytes = chunk_bytes
        head = fh.read(FILE_HEADER.size)
        if len(head) < FILE_HEADER.size or head[:4] != b"LOGG":
            raise BLFFormatError(f"{path}: not a BLF file (no LOGG header)")
        header = FILE_HEADER.unpack(head)
        self.start_s = systemtime_to_timestamp(header[14:22])
        self.offset = FILE_HEADER.size
        skip = header[1] - FILE_HEADER.size
        if skip > 0:
            self.offset += len(fh.read(skip))
        self.bad: list[BadRecord] = []
        self.skipped = 0

    # -- top level: containers ---------------------------------------------------------
    def _containers(self) -> Iterator[tuple[int, bytes | None]]:
        """(file offset, inflated data or None if the container was bad)."""
        while True:
            fh = self.fh  # replaced by a push-back wrapper after a resync
            at = self.offset
            base = fh.read(OBJ_BASE.size)
            if not base:
                return
            if len(base) < OBJ_BASE.size:
                self._bad(at, f"truncated object header ({len(base)} of 16 bytes)")
                return
            sig, _hs, _hv, size, otype = OBJ_BASE.unpack(base)
            if sig != b"LOBJ":
                found = self._resync(base, at)
                self._bad(
                    at,
                    f"expected object signature LOBJ, found {sig!r}: "
                    f"{self.offset - at} bytes skipped to the next object",
                )
                if not found:
                    return
                continue
            if size < OBJ_BASE.size:
                self._bad(at, f"object size {size} smaller than its header")
                self.offset += OBJ_BASE.size
                continue
            body = fh.read(size - OBJ_BASE.size)
            pad = fh.read(size % 4)
            self.offset += OBJ_BASE.size + len(body) + len(pad)
            if len(body) < size - OBJ_BASE.size:
                self._bad(at, f"truncated object: {size - OBJ_BASE.size - len(body)} bytes missing")
                return
            if otype != LOG_CONTAINER:
                self.skipped += 1
                continue
            method, _usize = CONTAINER.unpack_from(body)
            payload = body[CONTAINER.size :]
            if method == 0:
                yield at, payload
            elif method == 2:
                try:
                    yield at, zlib.decompress(payload)
                except zlib.error as exc:
                    self._bad(at, f"corrupt zlib container: {exc}")
                    yield at, None
            else:
                self._bad(at, f"unknown container compression method {method}")
                yield at, None

    def _resync(self, base: bytes, at: int) -> bool:
        """Skip forward to the next ``LOBJ`` after file offset ``at``; False at EOF."""
        buf, buf_at, start = base, at, 1
        while True:
            i = buf.find(b"LOBJ", start)
            if i >= 0:
                self.offset = buf_at + i
                self.fh = _Prepend(buf[i:], self.fh)
                return True
            chunk = self.fh.read(1 << 16)
            if not chunk:
                self.offset = buf_at + len(buf)
                return False
            keep = buf[-3:]
            buf_at += len(buf) - len(keep)
            buf, start = keep + chunk, 0

    def _bad(self, offset: int, reason: str) -> None:
        self.bad.append(BadRecord(self.path, None, offset, reason))

    # -- inner objects -----------------------------------------------------------------
    def batches(self) -> Iterator[FrameBatch]:
        tail = b""
        tail_at = 0
        parts: list[bytes] = []
        size = 0
        first_at = None
        for at, data in self._containers():
            if data is None:
                # the object stream is broken here: drop the partial object before it
                if tail or parts:
                    batch = self._parse(
                        b"".join([tail, *parts]), tail_at if tail else first_at, final=True
                    )
                    tail, parts, size, first_at = b"", [], 0, None
                    yield batch
                continue
            if first_at is None:
                first_at = at
            parts.append(data)
            size += len(data)
            if size >= self.chunk_bytes:
                stream = b"".join([tail, *parts])
                batch, rest = self._parse_keep_tail(stream, tail_at if tail else first_at)
                tail, tail_at = rest, at
                parts, size, first_at = [], 0, None
                yield batch
        stream = b"".join([tail, *parts])
        if stream:
            yield self._parse(stream, tail_at if tail else (first_at or 0), final=True)
        if self.bad or self.skipped:
            extra = FrameListBuilder().build()
            extra.bad, self.bad = self.bad, []
            extra.skipped_records, self.skipped = self.skipped, 0
            extra.records = extra.skipped_records
            yield extra

    def _parse(self, stream: bytes, at: int, final: bool) -> FrameBatch:
        batch, rest = self._parse_keep_tail(stream, at)
        if rest and final and (len(rest) >= 8 or any(rest)):
            batch.bad.append(
                BadRecord(self.path, None, at, f"truncated object at the end: {len(rest)} bytes")
            )
        return batch

    def _parse_keep_tail(self, stream: bytes, at: int) -> tuple[FrameBatch, bytes]:
        """Parse the complete objects of ``stream``; return the incomplete tail to carry over.

        ``at`` is the file offset of the container the stream starts in (for bad records).
        """
        arr = np.frombuffer(stream, np.uint8)
        n = arr.shape[0]
        bad: list[BadRecord] = []
        if n < 16:
            return _empty(0), stream
        cand = np.flatnonzero(
            (arr[:-3] == 76) & (arr[1:-2] == 79) & (arr[2:-1] == 66) & (arr[3:] == 74)
        )
        cand = cand[cand + 16 <= n]
        sizes = _u32(arr, cand + 8).astype(np.int64) if cand.shape[0] else cand
        cand = cand[sizes >= 16]
        sizes = sizes[sizes >= 16]
        if not cand.shape[0]:
            return _empty(0), stream
        ends = cand + sizes
        nxt = np.searchsorted(cand, ends)
        m = cand.shape[0]
        simple = (
            cand[0] < 8
            and bool((nxt[:-1] == np.arange(1, m)).all())
            and bool((cand[1:] - ends[:-1] < 8).all())
        )
        if simple:
            objs, oends = cand, ends
        else:
            keep = _walk_chain(cand, ends, nxt, bad, self.path, at)
            objs, oends = cand[keep], ends[keep]
        incomplete = np.flatnonzero(oends > n)
        if incomplete.shape[0]:
            k = int(incomplete[0])
            rest = stream[int(objs[k]) :]
            objs = objs[:k]
        else:
            rest = stream[int(oends[-1]) :]
        batch = self._objects(arr, objs, bad)
        batch.source_bytes = len(stream) - len(rest)
        return batch, rest

    def _objects(self, arr: np.ndarray, pos: np.ndarray, bad: list[BadRecord]) -> FrameBatch:
        otype = _u32(arr, pos + 12)
        hver = _u16(arr, pos + 6)
        batches = []
        is_can = (otype == CAN_MESSAGE) | (otype == CAN_MESSAGE2)
        for ver, dt in ((1, _CAN_V1), (2, _CAN_V2)):
            sel = pos[is_can & (hver == ver)]
            sel = sel[sel + dt.itemsize <= arr.shape[0]]
            if not sel.shape[0]:
                continue
            rec = _gather(arr, sel, dt.itemsize).view(dt)
            batches.append((sel, self._can_batch(rec)))
        other = pos[~is_can | ((hver != 1) & (hver != 2))]
        frames = FrameListBuilder()
        skipped = 0
        for p in other.tolist():
            kind = self._other_object(arr, p, frames, bad)
            skipped += kind
        parts = [b for _, b in batches]
        order_keys = [s for s, _ in batches]
        if len(frames):
            parts.append(frames.build())
            order_keys.append(np.asarray(frames.pos, np.int64))
        if not parts:
            out = _empty(0)
        else:
            out = concat_batches(parts)
            if len(parts) > 1:
                from canlog.frames import take

                order = np.argsort(np.concatenate(order_keys), kind="stable")
                out = take(out, order)
        out.bad = bad
        out.records = int(pos.shape[0])
        out.skipped_records = skipped
        return out

    def _can_batch(self, rec: np.ndarray) -> FrameBatch:
        factor = np.where(rec["flags"] == 1, 1e5, 1e9)
        # python-can: float(Decimal(ticks) * factor) + start -> the correctly rounded quotient
        ts = rec["ts"].astype(np.float64) / factor + self.start_s
        big = rec["ts"] >= np.uint64(2**53)
        if big.any():
            from decimal import Decimal

            for i in np.flatnonzero(big).tolist():
                f = Decimal("1e-5") if rec["flags"][i] == 1 else Decimal("1e-9")
                ts[i] = float(Decimal(int(rec["ts"][i])) * f) + self.start_s
        raw_id = rec["id"]
        dlc = rec["dlc"]
        length = np.minimum(dlc, 8).astype(np.uint8)
        data = np.ascontiguousarray(rec["data"])
        keep = np.arange(8) < length[:, None]
        if not keep.all():
            data = np.where(keep, data, np.uint8(0))
        chans = rec["channel"].astype(np.int64) - 1
        names = np.unique(chans)
        chan_codes = np.searchsorted(names, chans).astype(np.uint16)
        kind = np.where((rec["cflags"] & REMOTE_FLAG) != 0, KIND_REMOTE, KIND_DATA).astype(np.uint8)
        return FrameBatch(
            timestamp_s=ts,
            can_id=(raw_id & np.uint32(0x1FFFFFFF)).astype(np.uint32),
            is_extended=(raw_id & np.uint32(CAN_MSG_EXT)) != 0,
            length=length,
            data=data,
            kind=kind,
            channel=chan_codes,
            channels=[str(c) for c in names.tolist()],
        )

    def _other_object(self, arr, p: int, frames: FrameListBuilder, bad) -> int:
        """CAN FD / error / unknown objects one by one; returns 1 if skipped (not a frame)."""
        buf = arr.data
        _sig, hsize, hver, osize, otype = OBJ_BASE.unpack_from(buf, p)
        if hver == 1:
            flags, _, _, ticks = struct.unpack_from("<LHHQ", buf, p + 16)
            q = p + 32
        elif hver == 2:
            flags, _, _, ticks = struct.unpack_from("<LBxHQ8x", buf, p + 16)
            q = p + 40
        else:
            bad.append(BadRecord(self.path, None, None, f"unknown object header version {hver}"))
            return 0
        from decimal import Decimal

        factor = Decimal("1e-5") if flags == 1 else Decimal("1e-9")
        ts = float(Decimal(ticks) * factor) + self.start_s
        try:
            if otype == CAN_ERROR_EXT:
                ch = struct.unpack_from("<H", buf, q)[0]
                frames.add(ts, 0, False, b"", KIND_ERROR, str(ch - 1), pos=p)
                return 0
            if otype == CAN_FD_MESSAGE:
                ch, fl, _dlc, can_id, _, _, _fdf, valid, data = struct.unpack_from(
                    "<HBBLLBBB5x64s", buf, q
                )
                kind = KIND_REMOTE if fl & REMOTE_FLAG else KIND_DATA
                frames.add(
                    ts,
                    can_id & 0x1FFFFFFF,
                    bool(can_id & CAN_MSG_EXT),
                    data[:valid],
                    kind,
                    str(ch - 1),
                    pos=p,
                )
                return 0
            if otype == CAN_FD_MESSAGE_64:
                fields = struct.unpack_from("<BBBBLLLLLLLHBBL", buf, q)
                ch, _dlc, valid, _, can_id, _, fdf = fields[:7]
                ext_off = fields[13]
                avail = min(valid, (ext_off or osize) - hsize - 40)
                data = bytes(buf[q + 40 : q + 40 + max(avail, 0)]).ljust(valid, b"\0")
                kind = KIND_REMOTE if fdf & 0x0010 else KIND_DATA
                frames.add(
                    ts,
                    can_id & 0x1FFFFFFF,
                    bool(can_id & CAN_MSG_EXT),
                    data,
                    kind,
                    str(ch - 1),
                    pos=p,
                )
                return 0
        except struct.error as exc:
            bad.append(BadRecord(self.path, None, None, f"short object of type {otype}: {exc}"))
            return 0
        return 1


def _walk_chain(cand, ends, nxt, bad, path, at) -> np.ndarray:
    """Follow object sizes from the first candidate; stray "LOBJ" bytes inside data are skipped.

    A gap (no object within 8 bytes after an object's end) is reported and the walk resumes at
    the next candidate after that end.
    """
    keep = np.zeros(cand.shape[0], bool)
    i = 0
    m = cand.shape[0]
    cand_l, ends_l, nxt_l = cand.tolist(), ends.tolist(), nxt.tolist()
    if cand_l[0] >= 8:
        bad.append(BadRecord(path, None, at, f"{cand_l[0]} bytes before the first object"))
    while i < m:
        keep[i] = True
        j = nxt_l[i]
        if j >= m:
            break
        if cand_l[j] - ends_l[i] >= 8:
            bad.append(
                BadRecord(
                    path,
                    None,
                    at,
                    f"object chain broken after inflated offset {ends_l[i]}: "
                    f"{cand_l[j] - ends_l[i]} bytes skipped to the next object",
                )
            )
        i = j
    return keep


def _u32(arr: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return _gather(arr, pos, 4).view("<u4").reshape(-1)


def _u16(arr: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return _gather(arr, pos, 2).view("<u2").reshape(-1)


def _empty(nbytes: int) -> FrameBatch:
    b = FrameListBuilder().build()
    b.source_bytes = nbytes
    return b


class _Prepend:
    """A file object with some bytes pushed back in front (after a resync)."""

    def __init__(self, head: bytes, fh) -> None:
        self.head = head
        self.fh = fh

    def read(self, n: int = -1) -> bytes:
        if not self.head:
            return self.fh.read(n)
        if n < 0:
            out, self.head = self.head + self.fh.read(), b""
            return out
        out, self.head = self.head[:n], self.head[n:]
        if len(out) < n:
            out += self.fh.read(n - len(out))
        return out
