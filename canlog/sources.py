"""Open a log by its suffix (``.log .asc .blf .trc .csv`` and ``.gz`` of each) as work items.

A work item is a zero-argument callable that returns a :class:`FrameBatch`; the pipeline runs
them on worker threads. Text formats are cut into chunks of whole lines by the reading thread
(cheap: one ``rfind``), so parsing itself runs in parallel.
"""

from __future__ import annotations

import gzip
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from canlog.frames import BadRecord, FrameBatch, empty_batch

FORMATS = {".log": "candump", ".asc": "asc", ".blf": "blf", ".trc": "trc", ".csv": "csv"}

Work = Callable[[], FrameBatch]


class LogFormatError(ValueError):
    """The file's suffix names no supported format, or its content is not that format."""


def detect_format(path: str | Path) -> tuple[str, bool]:
    """(format name, gzipped) from the suffixes, e.g. ``x.blf.gz`` -> ("blf", True)."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    gz = bool(suffixes) and suffixes[-1] == ".gz"
    if gz:
        suffixes = suffixes[:-1]
    if not suffixes or suffixes[-1] not in FORMATS:
        known = ", ".join(sorted(FORMATS))
        raise LogFormatError(f"{path}: unknown log format (suffixes {known}, optionally .gz)")
    return FORMATS[suffixes[-1]], gz


def open_binary(path: str | Path, gz: bool):
    return gzip.open(path, "rb") if gz else open(path, "rb")


def text_chunks(fh, chunk_bytes: int) -> Iterator[memoryview]:
    """Chunks of whole lines from a binary file object, without copying them twice.

    Each chunk is read into its own buffer (workers may still hold the previous one); the
    partial line at the end is carried to the front of the next buffer. The buffers are not
    zero-filled first (``np.empty``; a ``bytearray`` would clear 16 MB per chunk only to
    overwrite it).
    """
    carry = b""
    while True:
        arr = np.empty(chunk_bytes + len(carry), np.uint8)
        buf = memoryview(arr)
        buf[: len(carry)] = carry
        got = fh.readinto(buf[len(carry) :])
        total = len(carry) + (got or 0)
        if not got:
            if carry:
                yield memoryview(bytes(carry))
            return
        cut = _last_newline(arr, total)
        if cut < 0:
            carry = bytes(buf[:total])
            continue
        carry = bytes(buf[cut + 1 : total])
        yield buf[: cut + 1]


def _last_newline(arr: np.ndarray, end: int, window: int = 1 << 16) -> int:
    """Index of the last ``\n`` in ``arr[:end]`` (-1 if none), searched from the end."""
    hi = end
    while hi > 0:
        lo = max(0, hi - window)
        pos = arr[lo:hi].tobytes().rfind(b"\n")
        if pos >= 0:
            return lo + pos
        hi = lo
    return -1


def work_items(
    path: str | Path, chunk_bytes: int = 16 << 20, asc_absolute: bool = False
) -> Iterator[Work]:
    """Work items for one file, in order. Errors opening it raise with the path in the text."""
    fmt, gz = detect_format(path)
    spath = str(path)
    if fmt == "candump":
        from canlog import candump

        def make(buf: memoryview) -> Work:
            # line numbers are chunk-relative; the pipeline adds the lines of earlier chunks
            return lambda: _relative(candump.parse_chunk(buf, spath, 1))

        yield from _text_works(spath, gz, chunk_bytes, make)
    elif fmt == "asc":
        from canlog import asc

        state = asc.AscState(absolute=asc_absolute)

        def make(buf: memoryview) -> Work:
            # header lines (date, base) change how later lines read: scan them in order
            prepared = asc.prepare_chunk(bytes(buf), 1, spath, state)
            return lambda: _relative(asc.parse_prepared(prepared))

        yield from _text_works(spath, gz, chunk_bytes, make)
    elif fmt == "blf":
        from canlog import blf

        fh = open_binary(path, gz)
        try:
            try:
                stream = blf.BLFStream(fh, spath, chunk_bytes)
            except blf.BLFFormatError as exc:
                raise LogFormatError(str(exc)) from None
            try:
                for batch in stream.batches():
                    yield _ready(batch)
            except _STREAM_ERRORS as exc:
                yield _bad_work(spath, exc, stream.offset)
        finally:
            fh.close()
    elif fmt in ("trc", "csv"):
        from canlog import pycan

        reader = pycan.read_trc if fmt == "trc" else pycan.read_csv
        try:
            for batch in reader(spath, gz, chunk_bytes):
                yield _ready(batch)
        except _STREAM_ERRORS as exc:
            yield _bad_work(spath, exc, None)


_STREAM_ERRORS = (EOFError, gzip.BadGzipFile, zlib.error, OSError)


def _relative(batch: FrameBatch) -> FrameBatch:
    batch.relative_lines = True
    return batch


def _ready(batch: FrameBatch) -> Work:
    return lambda: batch


def _text_works(path: str, gz: bool, chunk_bytes: int, make) -> Iterator[Work]:
    read = 0
    with open_binary(path, gz) as fh:
        try:
            for buf in text_chunks(fh, chunk_bytes):
                read += len(buf)
                yield make(buf)
        except _STREAM_ERRORS as exc:
            yield _bad_work(path, exc, read)


def _bad_work(path: str, exc: Exception, offset: int | None) -> Work:
    """A corrupt or truncated (gzip) stream: reported as a bad record, decoding stops there."""
    b = empty_batch()
    where = f" after {offset} bytes" if offset is not None else ""
    b.bad.append(BadRecord(path, None, offset, f"stream ends early or is corrupt{where}: {exc}"))
    return _ready(b)
