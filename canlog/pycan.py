"""PCAN ``.trc`` (through python-can's reader) and python-can ``.csv`` logs, line by line.

These formats have no speed target, so they use python-can's own parsing rules: ``.trc`` goes
through a thin ``can.TRCReader`` subclass that records the line number of every line it cannot
parse (python-can logs a warning or raises), ``.csv`` is python-can's
``timestamp,arbitration_id,extended,remote,error,dlc,data`` with base64 data, parsed here with
the same conversions so one bad line is reported instead of ending the file.
"""

from __future__ import annotations

import base64
import binascii
import gzip
from collections import Counter
from collections.abc import Iterator

from canlog.frames import (
    KIND_DATA,
    KIND_ERROR,
    KIND_REMOTE,
    BadRecord,
    FrameBatch,
    FrameListBuilder,
)

_BATCH = 200_000


def _open_text(path: str, gz: bool):
    if gz:
        return gzip.open(path, "rt", newline=None)
    return open(path, encoding="utf-8", errors="replace", newline=None)


class _CountingLines:
    """Iterates a text file and remembers the current line number."""

    def __init__(self, fh) -> None:
        self.fh = fh
        self.line = 0

    def __iter__(self):
        return self

    def __next__(self) -> str:
        text = next(self.fh)
        self.line += 1
        return text

    def close(self) -> None:
        self.fh.close()

    @property
    def closed(self) -> bool:
        return self.fh.closed


def read_trc(path: str, gz: bool, chunk_bytes: int = 0) -> Iterator[FrameBatch]:
    import can

    class Reader(can.TRCReader):
        def _parse_line(self, line):
            try:
                cols = tuple(line.split(maxsplit=self._num_columns))
                msg = self._parse_cols(cols)
            except (IndexError, ValueError, KeyError) as exc:
                bad.append(BadRecord(path, lines.line, None, f"cannot parse: {exc}", line[:120]))
                return None
            if msg is None:
                # python-can drops these silently (logging.info): count them by row type
                state["skipped"] += 1
                state["kinds"][_trc_row_kind(self, cols)] += 1
            return msg

    bad: list[BadRecord] = []
    state = {"skipped": 0, "kinds": Counter()}
    lines = _CountingLines(_open_text(path, gz))
    reader = Reader(lines)
    builder = FrameListBuilder()
    codes: dict[str, int] = {}
    count = 0
    try:
        for msg in reader:
            count += 1
            kind = (
                KIND_ERROR
                if msg.is_error_frame
                else KIND_REMOTE
                if msg.is_remote_frame
                else KIND_DATA
            )
            builder.add(
                msg.timestamp,
                msg.arbitration_id,
                msg.is_extended_id,
                bytes(msg.data),
                kind,
                str(msg.channel),
            )
            if len(builder) >= _BATCH:
                yield _finish(builder, codes, bad, state, lines)
                builder = FrameListBuilder()
        yield _finish(builder, codes, bad, state, lines)
    finally:
        lines.close()


#: PEAK TRC row types python-can does not return as messages.
TRC_ROW_NAMES = {
    "ER": "TRC error frame rows (ER)",
    "EC": "TRC error counter rows (EC)",
    "ST": "TRC status rows (ST)",
    "EV": "TRC event rows (EV)",
    "ET": "TRC error/trigger rows (ET)",
}


def _trc_row_kind(reader, cols) -> str:
    """The kind of a TRC row python-can skipped (its type column), for the summary."""
    try:
        if "T" in getattr(reader, "columns", {}):
            t = cols[reader.columns["T"]]
        elif len(cols) > 3 and cols[3] in ("Tx", "Rx", "Error", "Warng", "Status"):
            t = cols[3]
        elif len(cols) > 2 and cols[2] in ("Tx", "Rx", "Error", "Warng", "Status"):
            t = cols[2]
        else:
            t = "bus info" if len(cols) > 2 and cols[2] == "FFFFFFFF" else "other"
    except (IndexError, KeyError):
        t = "other"
    return TRC_ROW_NAMES.get(t, f"TRC {t} rows")


def _finish(builder, codes, bad, state, lines) -> FrameBatch:
    batch = builder.build(codes)
    batch.bad = list(bad)
    bad.clear()
    batch.skipped_records = state["skipped"]
    state["skipped"] = 0
    if state.get("kinds"):
        batch.other_kinds = state["kinds"]
        state["kinds"] = Counter()
    batch.records = len(batch) + len(batch.bad) + batch.skipped_records
    return batch


def parse_csv_line(line: str) -> tuple[float, int, bool, int, bytes]:
    """python-can CSV row -> (timestamp, id, extended, kind, data); ValueError if malformed."""
    fields = line.rstrip("\r\n").split(",")
    if len(fields) != 7:
        raise ValueError(f"expected 7 comma-separated fields, got {len(fields)}")
    timestamp, arbitration_id, extended, remote, error, dlc, data = fields
    ts = float(timestamp)
    can_id = int(arbitration_id, base=16)
    int(dlc)
    try:
        payload = base64.b64decode(data, validate=True)
    except binascii.Error as exc:
        raise ValueError(f"data {data!r} is not base64: {exc}") from None
    kind = KIND_ERROR if error == "1" else KIND_REMOTE if remote == "1" else KIND_DATA
    return ts, can_id, extended == "1", kind, payload


def read_csv(path: str, gz: bool, chunk_bytes: int = 0) -> Iterator[FrameBatch]:
    bad: list[BadRecord] = []
    state = {"skipped": 0}
    builder = FrameListBuilder()
    codes: dict[str, int] = {}
    with _open_text(path, gz) as fh:
        lines = _CountingLines(fh)
        for text in lines:
            if lines.line == 1:
                state["skipped"] += 1  # header, as python-can skips it
                continue
            if not text.strip():
                state["skipped"] += 1
                continue
            try:
                ts, can_id, ext, kind, data = parse_csv_line(text)
            except ValueError as exc:
                bad.append(BadRecord(path, lines.line, None, str(exc), text.strip()[:120]))
                continue
            builder.add(ts, can_id & 0x1FFFFFFF, ext, data, kind, "")
            if len(builder) >= _BATCH:
                yield _finish(builder, codes, bad, state, lines)
                builder = FrameListBuilder()
        yield _finish(builder, codes, bad, state, lines)
