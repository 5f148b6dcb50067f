"""The decode run: log files -> chunks -> (worker threads) match + decode -> summary + sinks.

Memory stays bounded whatever the log size: the reading thread hands out chunks of about
``chunk_bytes``, at most ``workers + 1`` chunks are in flight, and sinks flush to disk in
row groups. numpy releases the GIL in its loops, so two worker threads use both cores.
"""

from __future__ import annotations

import os
import sys
import time
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from canlog import dbcload, matching, sources
from canlog.decoded import MessageChunk, MessageTable
from canlog.frames import KIND_ERROR, KIND_REMOTE, FrameBatch
from canlog.summary import DecodeSummary, FileStats, MessageStats
from canlog.vdecode import MessageDecoder


@dataclass(frozen=True)
class DecodeOptions:
    match: str | None = None
    """``pgn`` (J1939 messages by PGN, any SA), ``pgn-sa``, ``id`` (exact), None: ``pgn`` for a
    J1939 DBC, else ``id``."""
    messages: tuple[str, ...] | None = None
    """Decode only these messages (others are still counted); None: all."""
    channel: str | None = None
    """Only frames of this interface / channel (candump ``can0``, BLF/ASC ``0``...); frames
    of other channels are counted in the summary and skipped. None: all channels."""
    chunk_bytes: int = 16 << 20
    """Bytes of log text (or inflated BLF objects) per chunk: bounds memory per worker."""
    workers: int = 2
    """Decoding threads (numpy releases the GIL); 1 decodes inline."""
    accept_long_frames: bool = False
    """Decode frames longer than the DBC length from their first bytes, as cantools'
    ``allow_excess`` does (they are still counted as wrong length)."""
    asc_absolute: bool = False
    """ASC: add the header's start time (python-can's ``relative_timestamp=False``)."""
    progress: bool | None = None
    """tqdm bar on stderr; None: only for inputs over 64 MB on a terminal."""
    strict_dbc: bool = False
    """Refuse a DBC that loads only by ignoring entries (unused ``VAL_``, DLC-0
    pseudo-messages; ``canlog.dbcload``) and use cantools' strict checks."""

    def __post_init__(self) -> None:
        if self.match is not None and self.match not in matching.MATCH_MODES:
            raise ValueError(f"match={self.match!r}: use one of {matching.MATCH_MODES}")
        if self.chunk_bytes < 4096:
            raise ValueError(f"chunk_bytes={self.chunk_bytes}: at least 4096")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers}: at least 1")


@dataclass
class ChunkResult:
    frames: int
    remote: int
    error: int
    unknown: Counter
    unsupported: Counter
    channels: Counter
    messages: dict[str, MessageChunk] = field(default_factory=dict)
    frames_by_message: dict[str, int] = field(default_factory=dict)
    wrong_length: dict[str, Counter] = field(default_factory=dict)
    padded: dict[str, int] = field(default_factory=dict)
    """J1939 frames shorter than their >8-byte DBC message, decoded padded with 0xFF."""
    status: dict[str, dict[str, dict[str, int]]] = field(default_factory=dict)
    sa_counts: dict[str, np.ndarray] = field(default_factory=dict)
    batch: FrameBatch | None = None
    other_channel: int = 0
    """Frames skipped because they are on another channel than ``DecodeOptions.channel``."""
    tp: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    """(timestamp, can_id, length, data) of J1939 BAM frames (TP.CM / TP.DT to global)."""


class Decoder:
    """Compiled DBC + match plan: decodes FrameBatches (thread-safe, no mutable state).

    ``db``: a cantools Database or a ``canlog.dbcload.CompiledDbc``.
    """

    def __init__(self, db, options: DecodeOptions = DecodeOptions()) -> None:
        self.options = options
        compiled = db if isinstance(db, dbcload.CompiledDbc) else dbcload.compile_db(db)
        self.compiled = compiled
        self.layouts, self.skipped = compiled.layouts, compiled.skipped
        self.targets = list(self.layouts) + list(compiled.stubs)
        self.mode = options.match or matching.default_mode(self.layouts)
        self.matcher = matching.Matcher(self.targets, self.mode)
        self.decoders = [MessageDecoder(m) for m in self.layouts]
        names = {m.name for m in self.layouts}
        if options.messages is not None:
            for n in options.messages:
                if n in self.skipped:
                    raise ValueError(f"message {n} cannot be decoded: {self.skipped[n]}")
            unknown = [n for n in options.messages if n not in names]
            if unknown:
                raise ValueError(
                    f"message(s) {', '.join(unknown)} not in the DBC "
                    f"(decodable: {', '.join(sorted(names))})"
                )
        self.selected = set(options.messages) if options.messages is not None else names

    def decode_batch(self, batch: FrameBatch) -> ChunkResult:
        channels = Counter()
        if len(batch):
            for code, count in enumerate(np.bincount(batch.channel).tolist()):
                if count:
                    name = batch.channels[code] if code < len(batch.channels) else ""
                    channels[name] += count
        other = 0
        if self.options.channel is not None and len(batch):
            codes = [i for i, c in enumerate(batch.channels) if c == self.options.channel]
            keep = np.isin(batch.channel, np.array(codes, np.uint16))
            other = len(batch) - int(np.count_nonzero(keep))
            if other:
                from canlog.frames import take

                batch = take(batch, np.flatnonzero(keep))
        n = len(batch)
        midx = self.matcher.match(batch) if n else np.zeros(0, np.int32)
        res = ChunkResult(
            frames=n,
            remote=int(np.count_nonzero(batch.kind == KIND_REMOTE)),
            error=int(np.count_nonzero(batch.kind == KIND_ERROR)),
            unknown=Counter(),
            unsupported=Counter(),
            channels=channels,
            batch=batch,
            other_channel=other,
        )
        unknown = np.flatnonzero(midx == matching.UNKNOWN)
        if unknown.shape[0]:
            key = batch.can_id[unknown].astype(np.uint64) | (
                batch.is_extended[unknown].astype(np.uint64) << np.uint64(32)
            )
            keys, counts = np.unique(key, return_counts=True)
            for k, c in zip(keys.tolist(), counts.tolist()):
                res.unknown[(bool(k >> 32), k & 0xFFFFFFFF)] += c
        if not n:
            return res
        pf = (batch.can_id >> np.uint32(16)) & np.uint32(0xFF)
        tp_rows = np.flatnonzero(
            batch.is_extended
            & (batch.kind == 0)
            & ((pf == 0xEC) | (pf == 0xEB))
            & (((batch.can_id >> np.uint32(8)) & np.uint32(0xFF)) == 0xFF)
        )
        if tp_rows.shape[0]:
            res.tp = (
                batch.timestamp_s[tp_rows],
                batch.can_id[tp_rows],
                batch.length[tp_rows],
                batch.data[tp_rows, :8],
            )
        shifted = (midx + 2).astype(np.uint16)  # NOT_DATA -> 0, UNKNOWN -> 1, messages from 2
        order = np.argsort(shifted, kind="stable")
        counts = np.bincount(shifted, minlength=len(self.targets) + 2)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        nlay = len(self.layouts)
        for j in np.flatnonzero(counts[2:]).tolist():
            idx = order[bounds[j + 2] : bounds[j + 3]]
            if j >= nlay:
                res.unsupported[self.targets[j].name] += int(idx.shape[0])
                continue
            dec = self.decoders[j]
            msg = dec.msg
            res.frames_by_message[msg.name] = int(idx.shape[0])
            lengths = batch.length[idx]
            exact = lengths == msg.length
            short = None
            if not exact.all():
                ok = lengths >= msg.length if self.options.accept_long_frames else exact
                if msg.j1939 and msg.length > 8:
                    # J1939 multi-packet PGs (DM1...) are variable length: a single frame or a
                    # shorter transfer carries the first bytes, the rest is "not available"
                    short = lengths < msg.length
                    if short.any():
                        res.padded[msg.name] = int(np.count_nonzero(short))
                        ok = ok | short
                    else:
                        short = None
                wrong = lengths[~(exact if short is None else exact | short)]
                if wrong.shape[0]:
                    res.wrong_length[msg.name] = Counter(
                        {int(v): int(c) for v, c in enumerate(np.bincount(wrong)) if c}
                    )
                idx = idx[ok]
                if short is not None:
                    short = short[ok]
            if msg.name not in self.selected or not idx.shape[0]:
                continue
            rows = dec.rows(batch.data, idx)
            if short is not None:
                sel = np.flatnonzero(short)
                pad = np.arange(rows.shape[1])[None, :] >= batch.length[idx[sel]][:, None]
                sub = rows[sel]
                sub[pad] = 0xFF
                rows[sel] = sub
            cols, status = dec.decode(rows)
            sa = da = None
            if msg.j1939:
                cid = batch.can_id[idx]
                sa = (cid & np.uint32(0xFF)).astype(np.uint8)
                res.sa_counts[msg.name] = np.bincount(sa, minlength=256)
                if ((msg.frame_id >> 16) & 0xFF) < 240:
                    da = ((cid >> np.uint32(8)) & np.uint32(0xFF)).astype(np.uint8)
            res.messages[msg.name] = MessageChunk(msg.name, batch.timestamp_s[idx], sa, da, cols)
            res.status[msg.name] = status
        return res


class Transport:
    """J1939 BAM reassembly across chunks (``canlog.bam``: ``controller.tp``'s rules), in log
    order.

    Completed transfers become frames of their PGN (e.g. EC1's 40 bytes) and are decoded like
    any other frame; aborted and unfinished transfers are counted in the summary.
    """

    def __init__(self, total_bytes: int = 0) -> None:
        from canlog.bam import BamState

        self.state = BamState()
        self.total_bytes = total_bytes

    def feed(self, tp, source_bytes: int = 0) -> FrameBatch | None:
        ts, ids, lengths, data = tp
        expected = None
        if source_bytes and self.total_bytes:  # this chunk's share of transport, run-wide
            expected = int(ts.shape[0] * max(self.total_bytes / source_bytes, 1.0))
        t, cid, size, payload = self.state.feed(ts, ids, lengths, data, expected=expected)
        if not t.shape[0]:
            return None
        n = t.shape[0]
        return FrameBatch(
            timestamp_s=t,
            can_id=cid,
            is_extended=np.ones(n, bool),
            length=np.minimum(size, 255).astype(np.uint8),
            data=payload,
            kind=np.zeros(n, np.uint8),
            channel=np.zeros(n, np.uint16),
            channels=[""],
        )

    def finish(self) -> None:
        self.state.finish()


def gap_limit_s(msg) -> float | None:
    """Gap that counts as "late": the DBC timeout if given, else 3 cycle times."""
    if msg.timeout_ms:
        return msg.timeout_ms / 1000.0
    if msg.cycle_time_ms:
        return 3 * msg.cycle_time_ms / 1000.0
    return None


class Sink:
    """Where decoded chunks go (files, memory). ``close`` returns the paths written."""

    def open(self, decoder: Decoder) -> None: ...

    def write(self, result: ChunkResult) -> None: ...

    def close(self) -> list[str]:
        return []


class MemorySink(Sink):
    def __init__(self) -> None:
        self.chunks: dict[str, list[MessageChunk]] = {}
        self.units: dict[str, dict[str, str]] = {}

    def open(self, decoder: Decoder) -> None:
        for d in decoder.decoders:
            self.units[d.name] = {s.name: s.unit for s in d.signals}

    def write(self, result: ChunkResult) -> None:
        for name, chunk in result.messages.items():
            self.chunks.setdefault(name, []).append(chunk)

    def tables(self) -> dict[str, MessageTable]:
        return {
            name: MessageTable.concat(name, chunks, self.units.get(name, {}))
            for name, chunks in self.chunks.items()
        }


def decode_logs(
    paths,
    dbc,
    sinks: list[Sink] | None = None,
    options: DecodeOptions = DecodeOptions(),
) -> DecodeSummary:
    """Decode log files (in the given order, as one stream) into the sinks; return the summary.

    ``dbc`` is a path or a loaded cantools Database. Raises ``LogFormatError`` for a file that
    cannot be opened as its format (the message names it); bad lines and blocks inside a file
    are reported in the summary, never raised.
    """
    if hasattr(dbc, "messages") or isinstance(dbc, dbcload.CompiledDbc):
        db = dbc
    else:
        db = dbcload.compile_file(dbc, strict=options.strict_dbc)
    decoder = Decoder(db, options)
    report = decoder.compiled.report
    sinks = sinks or []
    for s in sinks:
        s.open(decoder)
    summary = _new_summary(decoder, dbc)
    if report:
        summary.dbc_ignored = report
    paths = [str(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    for p in paths:
        sources.detect_format(p)
        if not os.path.exists(p):
            raise FileNotFoundError(f"{p}: no such log file")
    bar = _progress_bar(paths, options)
    transport = Transport(sum(os.path.getsize(p) for p in paths))
    start = time.perf_counter()
    pool = ThreadPoolExecutor(options.workers) if options.workers > 1 else None
    try:
        for p in paths:
            fmt, _ = sources.detect_format(p)
            fstats = FileStats(p, fmt)
            summary.files.append(fstats)
            pending: deque = deque()
            ctx = (summary, fstats, sinks, bar, transport, decoder)
            for work in sources.work_items(p, options.chunk_bytes, options.asc_absolute):
                if pool is None:
                    _consume(decoder.decode_batch(work()), *ctx)
                    continue
                pending.append(pool.submit(lambda w=work: decoder.decode_batch(w())))
                while len(pending) > options.workers:
                    _consume(pending.popleft().result(), *ctx)
            while pending:
                _consume(pending.popleft().result(), *ctx)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if bar is not None:
            bar.close()
    transport.finish()
    summary.transport_completed.update(transport.state.completed)
    summary.transport_aborted.update(transport.state.aborted)
    if transport.state.not_bam:
        summary.notes.append(
            f"{transport.state.not_bam} TP.CM frames to global were not BAM announcements "
            "(RTS/CTS control bytes; connection-mode transport is not reassembled)"
        )
    if transport.state.unusable_pgn:
        summary.notes.append(
            f"{transport.state.unusable_pgn} BAM transfers announced a PGN above 0x3FFFF "
            "(not decodable)"
        )
    summary.elapsed_s = time.perf_counter() - start
    for s in sinks:
        summary.outputs.extend(s.close())
    _finish_notes(summary)
    return summary


def decode_file(path, dbc, options: DecodeOptions = DecodeOptions()):
    """In-memory convenience: ``(tables by message name, summary)``; memory grows with the log."""
    sink = MemorySink()
    summary = decode_logs([path], dbc, [sink], options)
    return sink.tables(), summary


def _new_summary(decoder: Decoder, dbc) -> DecodeSummary:
    if isinstance(dbc, (str, Path)):
        name = str(dbc)
    else:
        name = dbc.name if isinstance(dbc, dbcload.CompiledDbc) else "<database>"
    s = DecodeSummary(dbc=name, match_mode=decoder.mode)
    for m in decoder.layouts:
        s.messages[m.name] = MessageStats(
            m.name,
            m.frame_id,
            m.j1939,
            m.cycle_time_ms,
            gap_limit_s(m),
            len(m.signals),
            m.length,
        )
    s.skipped_messages = dict(decoder.skipped)
    s.notes.extend(decoder.matcher.plan.notes)
    return s


def _consume(
    res: ChunkResult, summary: DecodeSummary, fstats: FileStats, sinks, bar, transport, decoder
) -> None:
    tp = res.tp
    source_bytes = res.batch.source_bytes if res.batch is not None else 0
    _merge(res, summary, fstats, sinks, bar)
    if tp is not None:
        assembled = transport.feed(tp, source_bytes)
        if assembled is not None:
            _merge(decoder.decode_batch(assembled), summary, None, sinks, None)


def _merge(res: ChunkResult, summary: DecodeSummary, fstats, sinks, bar) -> None:
    """Add one decoded chunk to the summary and the sinks; ``fstats`` None: reassembled."""
    batch = res.batch
    if fstats is None:  # messages reassembled from transport frames, not frames of the log
        _merge_messages(res, summary)
        res.batch = None
        for s in sinks:
            s.write(res)
        return
    base = fstats.records if batch.relative_lines else 0
    if res.frames:
        ts = batch.timestamp_s
        back = int(np.count_nonzero(ts[1:] < ts[:-1]))
        if fstats.last_ts is not None and ts[0] < fstats.last_ts:
            back += 1
        fstats.backwards += back
        fstats.last_ts = float(ts[-1])
    summary.frames += res.frames
    summary.other_channel_frames += res.other_channel
    summary.remote_frames += res.remote
    summary.error_frames += res.error
    summary.unknown.update(res.unknown)
    summary.unsupported.update(res.unsupported)
    summary.channels.update(res.channels)
    summary.add_bad(batch.bad, base, batch.bad_blocks)
    fstats.records += batch.records
    fstats.frames += res.frames + res.other_channel
    fstats.bad += batch.bad_count
    fstats.skipped_records += batch.skipped_records
    if batch.other_kinds:
        fstats.other_kinds.update(batch.other_kinds)
    _merge_messages(res, summary)
    res.batch = None  # free the frames before the sinks allocate
    for s in sinks:
        s.write(res)
    if bar is not None:
        bar.update(batch.source_bytes)
        bar.set_postfix_str(f"{summary.frames / 1e6:.1f} M frames", refresh=False)


def _merge_messages(res: ChunkResult, summary: DecodeSummary) -> None:
    for name, count in res.frames_by_message.items():
        summary.messages[name].frames += count
    for name, count in res.padded.items():
        summary.messages[name].padded += count
    for name, wrong in res.wrong_length.items():
        summary.messages[name].wrong_length.update(wrong)
    for name, chunk in res.messages.items():
        st = summary.messages[name]
        st.decoded += len(chunk)
        st.add_times(chunk.timestamp_s)
        counts = res.sa_counts.get(name)
        if counts is not None:
            for sa in np.flatnonzero(counts).tolist():
                st.source_addresses[sa] += int(counts[sa])
        for sig, by_status in res.status.get(name, {}).items():
            st.nulls.setdefault(sig, Counter()).update(by_status)


def _progress_bar(paths: list[str], options: DecodeOptions):
    total = 0
    gz = False
    for p in paths:
        total += os.path.getsize(p)
        gz |= p.lower().endswith(".gz")
    show = options.progress
    if show is None:
        show = total > 64 << 20 and sys.stderr.isatty()
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(
        total=None if gz else total,
        unit="B",
        unit_scale=True,
        desc="decoding",
        file=sys.stderr,
        dynamic_ncols=True,
    )


def _finish_notes(summary: DecodeSummary) -> None:
    summary.check_timing()
    back = [f for f in summary.files if f.backwards]
    if back:
        summary.notes.append(
            "timestamps step backwards ("
            + ", ".join(f"{Path(f.path).name}: {f.backwards} times" for f in back)
            + "); frames are kept in file order"
        )
    for m in summary.messages.values():
        if m.backwards:
            summary.notes.append(
                f"{m.name}: timestamps go backwards {m.backwards} times (log not in time order?)"
            )
    multi = [m.name for m in summary.messages.values() if len(m.source_addresses) > 1]
    if multi:
        summary.notes.append(
            "from several source addresses (see the source_address column): " + ", ".join(multi)
        )
    if summary.unknown and summary.decoded_frames == 0:
        summary.notes.append(
            "no frame matched the DBC: wrong DBC for this log, or try --match pgn / --match id"
        )


def tune_malloc() -> bool:
    """Keep freed large blocks in the heap (glibc ``mallopt``) instead of unmapping them.

    Every chunk allocates and frees the same few tens of MB of arrays; with glibc's defaults
    each of those is a fresh ``mmap`` whose pages fault in again, which costs about as much as
    the decoding itself. Process-wide, so only the CLI and the benchmark call it. Returns
    False where it is not available (non-glibc).
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        ok = libc.mallopt(m_mmap_threshold, 1 << 30) and libc.mallopt(m_trim_threshold, 1 << 30)
        return bool(ok)
    except (OSError, AttributeError):
        return False
