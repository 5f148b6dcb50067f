"""What a decode run saw: per-message counts, rates and gaps, unknown IDs, bad records.

Accumulated chunk by chunk in log order (the gap across a chunk boundary is included), printed
as a table and optionally written as JSON, so a user can see at a glance what was decoded,
what was not, and why.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from controller import j1939

MAX_BAD_KEPT = 200
"""Bad records kept with their text in the summary (all are counted)."""
MIN_RATE_FRAMES = 10
"""A message's rate is shown only from this many decoded frames (two frames say nothing)."""
SAME_PERIOD = 0.05
"""Relative tolerance for "these messages arrive at the same period" (lockstep detection)."""


@dataclass
class MessageStats:
    name: str
    frame_id: int
    j1939: bool
    cycle_time_ms: int | None
    gap_limit_s: float | None
    signals: int = 0
    length: int = 8
    """Data bytes the DBC gives the message."""
    frames: int = 0
    decoded: int = 0
    wrong_length: Counter = field(default_factory=Counter)
    first_s: float | None = None
    last_s: float | None = None
    max_gap_s: float = 0.0
    max_gap_at_s: float | None = None
    late: int = 0
    backwards: int = 0
    padded: int = 0
    """J1939 frames shorter than a >8-byte DBC message (single-frame DM1...), decoded with the
    missing bytes as 0xFF (not available)."""
    period_samples: list = field(default_factory=list)
    """(gaps, median gap) per chunk: the message's typical period in the log's time."""
    source_addresses: Counter = field(default_factory=Counter)
    nulls: dict[str, Counter] = field(default_factory=dict)

    def add_times(self, ts: np.ndarray) -> None:
        """Rates and gaps of the frames decoded in this chunk (in log order)."""
        if not ts.shape[0]:
            return
        if self.last_s is not None:
            ts_all = np.concatenate([[self.last_s], ts])
        else:
            ts_all = ts
            self.first_s = float(ts[0])
        if ts_all.shape[0] > 1:
            gaps = np.diff(ts_all)
            i = int(np.argmax(gaps))
            if gaps[i] > self.max_gap_s:
                self.max_gap_s = float(gaps[i])
                self.max_gap_at_s = float(ts_all[i])
            if self.gap_limit_s is not None:
                self.late += int(np.count_nonzero(gaps > self.gap_limit_s))
            self.backwards += int(np.count_nonzero(gaps < 0))
            k = gaps.shape[0] // 2
            self.period_samples.append((gaps.shape[0], float(np.partition(gaps, k)[k])))
        self.last_s = float(ts[-1])

    @property
    def typical_period_s(self) -> float | None:
        """Median gap (chunk medians weighted by their gaps); None under MIN_RATE_FRAMES."""
        if self.decoded < MIN_RATE_FRAMES or not self.period_samples:
            return None
        samples = sorted(self.period_samples, key=lambda s: s[1])
        half = sum(n for n, _ in samples) / 2
        acc = 0
        for n, med in samples:
            acc += n
            if acc >= half:
                return med
        return samples[-1][1]

    @property
    def rate_hz(self) -> float | None:
        if self.decoded < MIN_RATE_FRAMES or self.first_s is None or self.last_s is None:
            return None
        span = self.last_s - self.first_s
        return (self.decoded - 1) / span if span > 0 else None

    def as_dict(self) -> dict:
        d = {
            "name": self.name,
            "frame_id": f"0x{self.frame_id:X}",
            "pgn": j1939.pgn_of(self.frame_id) if self.j1939 else None,
            "frames": self.frames,
            "decoded": self.decoded,
            "length": self.length,
            "wrong_length": {str(k): v for k, v in sorted(self.wrong_length.items())},
            "first_s": self.first_s,
            "last_s": self.last_s,
            "rate_hz": self.rate_hz,
            "cycle_time_ms": self.cycle_time_ms,
            "max_gap_s": self.max_gap_s if self.decoded > 1 else None,
            "max_gap_at_s": self.max_gap_at_s,
            "gap_limit_s": self.gap_limit_s,
            "gaps_over_limit": self.late,
            "typical_period_s": self.typical_period_s,
            "timestamps_backwards": self.backwards,
            "padded_short_frames": self.padded,
            "signals": self.signals,
            "nulls": {k: dict(v) for k, v in self.nulls.items() if v},
        }
        if self.j1939:
            d["source_addresses"] = {
                f"0x{k:02X}": v for k, v in sorted(self.source_addresses.items())
            }
        return d


@dataclass
class FileStats:
    path: str
    format: str
    records: int = 0
    frames: int = 0
    bad: int = 0
    skipped_records: int = 0
    backwards: int = 0
    """Times a frame's timestamp is earlier than the one before it (file order is kept)."""
    last_ts: float | None = None
    other_kinds: Counter = field(default_factory=Counter)
    """Skipped (non-frame) records by kind, where the reader tells them apart."""


@dataclass
class DecodeSummary:
    dbc: str
    match_mode: str
    messages: dict[str, MessageStats] = field(default_factory=dict)
    files: list[FileStats] = field(default_factory=list)
    frames: int = 0
    """Frames considered (all of them, or those on the selected channel)."""
    other_channel_frames: int = 0
    remote_frames: int = 0
    error_frames: int = 0
    unknown: Counter = field(default_factory=Counter)
    """(is_extended, id) -> count of data frames no message claimed."""
    unsupported: Counter = field(default_factory=Counter)
    """message name -> frames of messages the decoder cannot decode (multiplexed...)."""
    skipped_messages: dict[str, str] = field(default_factory=dict)
    bad_count: int = 0
    bad: list = field(default_factory=list)
    channels: Counter = field(default_factory=Counter)
    transport_completed: Counter = field(default_factory=Counter)
    """PGN -> J1939 BAM transfers reassembled (and decoded if the DBC has the PGN)."""
    transport_aborted: Counter = field(default_factory=Counter)
    """reason -> BAM transfers given up (timeout, out_of_sequence, ...; unfinished at the end
    count as timeout)."""
    notes: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0
    outputs: list[str] = field(default_factory=list)
    dbc_ignored: object = None
    """``canlog.dbcload.LoadReport`` of what loading the DBC ignored (None: nothing)."""
    bad_by_kind: Counter = field(default_factory=Counter)
    """Bad records by kind (the reason's first words, e.g. "32 data bytes")."""
    timing_real_time: bool | None = None
    """False when the log's timestamps do not follow the DBC cycle times as a real-time
    recording would (a lockstep / simulated-time log): rates and gaps are then in log time
    and "late" counts are not meaningful. None: not enough cyclic messages to tell."""
    timing_note: str = ""

    def add_bad(self, records, line_base: int = 0, blocks=()) -> None:
        """Count bad records (and bulk ``BadBlock``s); keep the first MAX_BAD_KEPT in line
        order (their line numbers + ``line_base``: chunk-relative numbers made absolute)."""
        self.bad_count += len(records) + sum(len(b) for b in blocks)
        if len(records) > 64:
            kinds = Counter(b.reason for b in records)
            for reason, n in kinds.items():
                self.bad_by_kind[bad_kind(reason)] += n
        else:
            self.bad_by_kind.update(bad_kind(b.reason) for b in records)
        for b in blocks:
            self.bad_by_kind[bad_kind(b.reason)] += len(b)
        room = MAX_BAD_KEPT - len(self.bad)
        if room <= 0:
            return
        keep = [
            dataclasses.replace(b, line=b.line + line_base)
            if line_base and b.line is not None
            else b
            for b in records[:room]
        ]
        if blocks:
            for b in blocks:
                keep.extend(b.records(room, line_base))
            keep.sort(key=lambda r: (r.line is None, r.line or 0))
        self.bad.extend(keep[:room])

    def check_timing(self) -> None:
        """Decide whether timestamps are real time: set ``timing_real_time`` / ``timing_note``.

        A real-time log carries each cyclic message near its DBC cycle time, so messages with
        different cycle times arrive at different periods. A lockstep log (the plant stamps
        ``start + sim time``, one burst per control period) carries them all at the control
        period. The log is called not real time when at least two messages whose DBC cycles
        differ by 2x or more arrive at the same typical period (within SAME_PERIOD) that is
        at least twice the faster one's cycle.
        """
        cyclic = [
            (m.cycle_time_ms / 1000.0, m.typical_period_s, m.name)
            for m in self.messages.values()
            if m.cycle_time_ms and m.typical_period_s
        ]
        if len(cyclic) < 2:
            self.timing_real_time = None
            return
        worst = None
        for i, (ci, pi, ni) in enumerate(cyclic):
            for cj, pj, nj in cyclic[i + 1 :]:
                fast, slow = (ci, cj) if ci < cj else (cj, ci)
                if slow < 2 * fast or abs(pi - pj) > SAME_PERIOD * max(pi, pj):
                    continue
                if pi >= 2 * fast and (worst is None or slow / fast > worst[0]):
                    worst = (slow / fast, ni, nj, ci, cj, pi)
        self.timing_real_time = worst is None
        if worst is not None:
            _, ni, nj, ci, cj, p = worst
            self.timing_note = (
                f"timestamps are not real time (lockstep or simulated-time log?): {ni} "
                f"(DBC cycle {ci * 1e3:g} ms) and {nj} ({cj * 1e3:g} ms) both arrive every "
                f"{p * 1e3:.4g} ms; rates and gaps are in log time and 'late' (gaps over the "
                "DBC timeout) is not shown"
            )

    @property
    def unknown_frames(self) -> int:
        return sum(self.unknown.values())

    @property
    def decoded_frames(self) -> int:
        return sum(m.decoded for m in self.messages.values())

    def as_dict(self) -> dict:
        return {
            "dbc": self.dbc,
            "match": self.match_mode,
            "files": [
                {
                    **{k: v for k, v in vars(f).items() if k not in ("last_ts", "other_kinds")},
                    "other_records_by_kind": dict(f.other_kinds),
                }
                for f in self.files
            ],
            "frames": self.frames,
            "other_channel_frames": self.other_channel_frames,
            "decoded_frames": self.decoded_frames,
            "remote_frames": self.remote_frames,
            "error_frames": self.error_frames,
            "unknown_frames": self.unknown_frames,
            "unknown_ids": [
                _unknown_entry(ext, cid, n) for (ext, cid), n in self.unknown.most_common()
            ],
            "unsupported_message_frames": dict(self.unsupported),
            "skipped_messages": self.skipped_messages,
            "bad_records": self.bad_count,
            "bad_records_by_kind": dict(self.bad_by_kind.most_common()),
            "bad_examples": [b.as_dict() for b in self.bad],
            "dbc_ignored": self.dbc_ignored.as_dict() if self.dbc_ignored else None,
            "timing_real_time": self.timing_real_time,
            "timing_note": self.timing_note,
            "channels": dict(self.channels),
            "transport": {
                "completed": {f"0x{k:05X}": v for k, v in self.transport_completed.items()},
                "aborted": dict(self.transport_aborted),
            },
            "messages": [m.as_dict() for m in self.messages.values() if m.frames],
            "messages_not_seen": [m.name for m in self.messages.values() if not m.frames],
            "notes": self.notes,
            "elapsed_s": self.elapsed_s,
            "frames_per_s": self.frames / self.elapsed_s if self.elapsed_s > 0 else None,
            "outputs": self.outputs,
        }

    def write_json(self, path) -> None:
        with open(path, "w") as fh:
            json.dump(self.as_dict(), fh, indent=2)
            fh.write("\n")

    def render(self, max_rows: int = 20) -> str:
        """Human-readable summary (the CLI prints this)."""
        lines = []
        rate = f", {self.frames / self.elapsed_s / 1e6:.2f} M frames/s" if self.elapsed_s else ""
        lines.append(
            f"{self.frames} frames in {self.elapsed_s:.2f} s{rate}; decoded {self.decoded_frames}"
            + (
                f" (incl. {sum(self.transport_completed.values())} reassembled BAM messages)"
                if self.transport_completed
                else ""
            )
            + ", "
            f"unknown {self.unknown_frames}, remote {self.remote_frames}, "
            f"error {self.error_frames}, bad records {self.bad_count}  (match: {self.match_mode})"
        )
        if self.dbc_ignored:
            lines.append(f"  DBC {self.dbc}: ignored {self.dbc_ignored.describe()}")
        for f in self.files:
            back = f", timestamps step back {f.backwards} times" if f.backwards else ""
            kinds = ""
            if f.other_kinds:
                kinds = " (" + ", ".join(f"{k}: {n}" for k, n in f.other_kinds.most_common()) + ")"
            lines.append(
                f"  {f.path} [{f.format}]: {f.frames} frames, {f.bad} bad, "
                f"{f.skipped_records} other records{kinds}{back}"
            )
        if len(self.channels) > 1:
            chans = ", ".join(f"{c or '?'}: {n}" for c, n in self.channels.most_common())
            how = (
                f"only the selected channel decoded, {self.other_channel_frames} frames skipped"
                if self.other_channel_frames
                else "decoded together; --channel selects one"
            )
            lines.append(f"  channels: {chans} ({how})")
        seen = [m for m in self.messages.values() if m.frames]
        if seen:
            lines.append("")
            lines.append(
                "timing columns use the log's timestamps as wall time"
                + (" (these are not; see the note below)" if self.timing_real_time is False else "")
                + f"; rates need {MIN_RATE_FRAMES}+ frames"
            )
            lines.append(
                f"{'message':<22}{'frames':>10}{'decoded':>10}{'rate Hz':>9}{'max gap s':>11}"
                f"{'late':>7}{'bad DLC':>9}{'null %':>8}  SA"
            )
            for m in seen:
                nulls = sum(sum(c.values()) for c in m.nulls.values())
                cells = m.decoded * max(m.signals, 1)
                null_pct = 100.0 * nulls / cells if cells else 0.0
                sas = ",".join(f"{k:02X}" for k, _ in m.source_addresses.most_common(4))
                if len(m.source_addresses) > 4:
                    sas += ",..."
                rate = f"{m.rate_hz:.1f}" if m.rate_hz else "-"
                gap = f"{m.max_gap_s:.3f}" if m.decoded > 1 else "-"
                late = "-" if self.timing_real_time is False or m.gap_limit_s is None else m.late
                lines.append(
                    f"{m.name:<22}{m.frames:>10}{m.decoded:>10}{rate:>9}{gap:>11}"
                    f"{late:>7}{sum(m.wrong_length.values()):>9}{null_pct:>8.1f}  {sas}"
                )
            for m in seen:
                if m.wrong_length:
                    got = " ".join(f"{k}:{v}" for k, v in sorted(m.wrong_length.items()))
                    n = sum(m.wrong_length.values())
                    lines.append(
                        f"  {m.name}: {n} frames not {m.length} bytes long were not decoded "
                        f"(length:frames {got})"
                    )
            for m in seen:
                if m.padded:
                    lines.append(
                        f"  {m.name}: {m.padded} frames shorter than {m.length} bytes "
                        "(J1939 single-frame form) decoded with the missing bytes as "
                        "not available (0xFF)"
                    )
        if self.transport_completed or self.transport_aborted:
            done = ", ".join(f"PGN 0x{k:05X}: {v}" for k, v in self.transport_completed.items())
            lost = ", ".join(f"{k}: {v}" for k, v in self.transport_aborted.items())
            lines.append(
                f"J1939 BAM transfers reassembled: {done or 'none'}"
                + (f"; given up: {lost}" if lost else "")
            )
        missing = [m.name for m in self.messages.values() if not m.frames]
        if missing:
            more = f", ... {len(missing) - 30} more" if len(missing) > 30 else ""
            lines.append(f"not in the log: {', '.join(missing[:30])}{more}")
        if self.skipped_messages:
            lines.append("")
            lines.append("not supported (not decoded):")
            for name, reason in self.skipped_messages.items():
                n = self.unsupported.get(name, 0)
                lines.append(f"  {name}: {reason} ({n} frames in the log)")
        if self.unknown:
            lines.append("")
            lines.append(
                f"unknown IDs ({len(self.unknown)} distinct, {self.unknown_frames} frames; "
                "not in the DBC under the match mode):"
            )
            for (ext, cid), n in self.unknown.most_common(max_rows):
                e = _unknown_entry(ext, cid, n)
                extra = f"  PGN 0x{e['pgn']:05X} SA 0x{e['sa']:02X}" if ext else ""
                lines.append(f"  {e['id']:>10}{n:>10}{extra}")
            if len(self.unknown) > max_rows:
                lines.append(f"  ... {len(self.unknown) - max_rows} more (see the JSON summary)")
        if self.bad_count:
            lines.append("")
            kinds = ", ".join(f"{k}: {n}" for k, n in self.bad_by_kind.most_common(8))
            extra = len(self.bad_by_kind) - 8
            more = f", ... {extra} more kinds" if extra > 0 else ""
            lines.append(f"bad records: {self.bad_count} (not frames; by kind: {kinds}{more})")
            for b in self.bad[:max_rows]:
                text = f"  | {printable(b.text)}" if b.text else ""
                lines.append(f"  {printable(b.where())}: {printable(b.reason)}{text}")
        if self.timing_note:
            lines.append(f"note: {self.timing_note}")
        for note in self.notes:
            lines.append(f"note: {note}")
        for out in self.outputs:
            lines.append(f"wrote {out}")
        return "\n".join(lines)


def printable(text: str, limit: int = 160) -> str:
    """``text`` safe for a terminal: control and non-ASCII characters as escapes (``\\x1b``),
    cut to ``limit`` characters. Bad-record excerpts come from binary garbage too."""
    out = []
    for ch in text:
        o = ord(ch)
        if 32 <= o < 127:
            out.append(ch)
        elif ch == "\t":
            out.append("\\t")
        elif o < 256:
            out.append(f"\\x{o:02x}")
        else:
            out.append(ch.encode("unicode_escape").decode("ascii"))
    s = "".join(out)
    return s if len(s) <= limit else s[:limit] + "..."


@functools.lru_cache(maxsize=4096)
def bad_kind(reason: str) -> str:
    """A bad record's kind for counting: its reason with numbers and quoted text generalised
    ("39 data bytes is not a CAN or CAN FD length" -> "N data bytes is not a CAN or CAN FD
    length"), so thousands of records sum up in a few lines."""
    reason = re.sub(r"'(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\"", "'...'", reason)
    reason = re.sub(r"\b\d+\b", "N", reason)
    return reason[:80]


def _unknown_entry(ext: bool, cid: int, n: int) -> dict:
    d = {"id": f"0x{cid:08X}" if ext else f"0x{cid:03X}", "extended": ext, "frames": n}
    if ext:
        d["pgn"] = j1939.pgn_of(cid)
        d["sa"] = j1939.source_address(cid)
    return d
