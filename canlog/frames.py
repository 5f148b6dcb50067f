"""Columnar batches of CAN frames: what every log reader produces and the decoder consumes.

A batch holds one chunk of a log as numpy arrays (one entry per frame) instead of one Python
object per frame; that is what lets the decoder run at millions of frames per second.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

#: Kinds of records that are not data frames; counted, never decoded.
KIND_DATA = 0
KIND_REMOTE = 1
KIND_ERROR = 2


@dataclass(frozen=True)
class BadRecord:
    """One line or block a reader could not parse: where it is and why."""

    path: str
    line: int | None
    """1-based line number for text logs."""
    offset: int | None
    """Byte offset (in the decompressed stream) for binary logs."""
    reason: str
    text: str = ""

    def where(self) -> str:
        if self.line is not None:
            return f"{self.path}:{self.line}"
        return f"{self.path}@{self.offset}"

    def as_dict(self) -> dict:
        return {
            "path": self.path,
            "line": self.line,
            "offset": self.offset,
            "reason": self.reason,
            "text": self.text,
        }


@dataclass
class BadBlock:
    """Many bad records of one kind found at once (vectorised): line numbers and one reason.

    A log with 5 % malformed lines has hundreds of thousands of them; one object per line
    would cost more than decoding the good ones. The summary counts them all and turns only
    the first few into :class:`BadRecord` (with their text).
    """

    path: str
    lines: np.ndarray
    """1-based line numbers (chunk-relative when the batch's ``relative_lines`` is set)."""
    reason: str
    texts: list[str]
    """Excerpts of the first lines (at most as many as the summary keeps)."""

    def __len__(self) -> int:
        return int(self.lines.shape[0])

    def records(self, limit: int, line_base: int = 0) -> list[BadRecord]:
        return [
            BadRecord(self.path, int(line) + line_base, None, self.reason, text)
            for line, text in zip(self.lines[:limit].tolist(), self.texts[:limit])
        ]


@dataclass
class FrameBatch:
    """Frames of one chunk, in log order.

    ``data`` is ``(n, width)`` uint8, zero-padded beyond each frame's ``length``; width is 8 unless
    the chunk holds CAN FD frames longer than 8 bytes (then 64).
    """

    timestamp_s: np.ndarray  # float64
    can_id: np.ndarray  # uint32, 29 or 11 bits (flags removed)
    is_extended: np.ndarray  # bool
    length: np.ndarray  # uint8: number of data bytes (the DLC for classic CAN)
    data: np.ndarray  # uint8 (n, width)
    kind: np.ndarray  # uint8: KIND_DATA / KIND_REMOTE / KIND_ERROR
    channel: np.ndarray  # uint16 code into ``channels``
    channels: list[str] = field(default_factory=list)
    bad: list[BadRecord] = field(default_factory=list)
    bad_blocks: list[BadBlock] = field(default_factory=list)
    """Bad records found in bulk (see :class:`BadBlock`); counted with ``bad``."""
    records: int = 0
    """Lines or objects the reader looked at (frames + bad + skipped non-frame records)."""
    skipped_records: int = 0
    """Records that are not frames (comments, headers, events): not errors, just counted."""
    source_bytes: int = 0
    """Bytes of the input consumed for this batch (for the progress bar)."""
    other_kinds: Counter | None = None
    """Kinds of the skipped records when the reader tells them apart (TRC status rows...)."""
    relative_lines: bool = False
    """Line numbers in ``bad`` count from the chunk's first line (the pipeline fixes them)."""

    def __len__(self) -> int:
        return int(self.timestamp_s.shape[0])

    @property
    def bad_count(self) -> int:
        return len(self.bad) + sum(len(b) for b in self.bad_blocks)

    @property
    def width(self) -> int:
        return int(self.data.shape[1])


def empty_batch(width: int = 8) -> FrameBatch:
    return FrameBatch(
        timestamp_s=np.zeros(0, np.float64),
        can_id=np.zeros(0, np.uint32),
        is_extended=np.zeros(0, bool),
        length=np.zeros(0, np.uint8),
        data=np.zeros((0, width), np.uint8),
        kind=np.zeros(0, np.uint8),
        channel=np.zeros(0, np.uint16),
    )


class FrameListBuilder:
    """Collects frames one at a time (slow paths: rare line shapes, python-can readers)."""

    def __init__(self) -> None:
        self.ts: list[float] = []
        self.ids: list[int] = []
        self.ext: list[bool] = []
        self.data: list[bytes] = []
        self.kind: list[int] = []
        self.chan: list[str] = []
        self.pos: list[int] = []

    def add(
        self,
        ts: float,
        can_id: int,
        ext: bool,
        data: bytes,
        kind: int = KIND_DATA,
        channel: str = "",
        pos: int = 0,
    ) -> None:
        self.ts.append(ts)
        self.ids.append(can_id)
        self.ext.append(ext)
        self.data.append(bytes(data))
        self.kind.append(kind)
        self.chan.append(channel)
        self.pos.append(pos)

    def __len__(self) -> int:
        return len(self.ts)

    def build(self, channel_codes: dict[str, int] | None = None) -> FrameBatch:
        """Arrays for the collected frames; ``channel_codes`` is extended with new names."""
        n = len(self.ts)
        longest = max((len(d) for d in self.data), default=0)
        width = 8 if longest <= 8 else 64
        data = np.zeros((n, width), np.uint8)
        for i, d in enumerate(self.data):
            if d:
                data[i, : len(d)] = np.frombuffer(d[:width], np.uint8)
        codes = {} if channel_codes is None else channel_codes
        chan = np.empty(n, np.uint16)
        for i, c in enumerate(self.chan):
            chan[i] = codes.setdefault(c, len(codes))
        names = [""] * len(codes)
        for name, code in codes.items():
            names[code] = name
        return FrameBatch(
            timestamp_s=np.asarray(self.ts, np.float64),
            can_id=np.asarray(self.ids, np.uint32),
            is_extended=np.asarray(self.ext, bool),
            length=np.asarray([min(len(d), 255) for d in self.data], np.uint8),
            data=data,
            kind=np.asarray(self.kind, np.uint8),
            channel=chan,
            channels=names,
        )


def widen(data: np.ndarray, width: int) -> np.ndarray:
    if data.shape[1] >= width:
        return data
    out = np.zeros((data.shape[0], width), np.uint8)
    out[:, : data.shape[1]] = data
    return out


def concat_batches(batches: list[FrameBatch]) -> FrameBatch:
    """Concatenate batches (channel codes are remapped onto one name list)."""
    batches = [b for b in batches if b is not None]
    if not batches:
        return empty_batch()
    if len(batches) == 1:
        return batches[0]
    width = max(b.width for b in batches)
    index: dict[str, int] = {}
    chans = []
    for b in batches:
        remap = np.array([index.setdefault(c, len(index)) for c in b.channels] or [0], np.uint16)
        chans.append(remap[b.channel] if len(b) else b.channel)
    names = [""] * len(index)
    for name, code in index.items():
        names[code] = name
    out = FrameBatch(
        timestamp_s=np.concatenate([b.timestamp_s for b in batches]),
        can_id=np.concatenate([b.can_id for b in batches]),
        is_extended=np.concatenate([b.is_extended for b in batches]),
        length=np.concatenate([b.length for b in batches]),
        data=np.concatenate([widen(b.data, width) for b in batches]),
        kind=np.concatenate([b.kind for b in batches]),
        channel=np.concatenate(chans),
        channels=names,
    )
    for b in batches:
        out.bad.extend(b.bad)
        out.bad_blocks.extend(b.bad_blocks)
        out.records += b.records
        out.skipped_records += b.skipped_records
        out.source_bytes += b.source_bytes
    return out


def take(batch: FrameBatch, rows: np.ndarray) -> FrameBatch:
    """The frames at ``rows`` (an index or boolean array), keeping the batch's bookkeeping."""
    return FrameBatch(
        timestamp_s=batch.timestamp_s[rows],
        can_id=batch.can_id[rows],
        is_extended=batch.is_extended[rows],
        length=batch.length[rows],
        data=batch.data[rows],
        kind=batch.kind[rows],
        channel=batch.channel[rows],
        channels=batch.channels,
        bad=batch.bad,
        bad_blocks=batch.bad_blocks,
        records=batch.records,
        skipped_records=batch.skipped_records,
        source_bytes=batch.source_bytes,
        other_kinds=batch.other_kinds,
        relative_lines=batch.relative_lines,
    )
