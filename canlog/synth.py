"""Synthetic logs for tests and benchmarks: realistic message mixes from any DBC layout.

``random_frames`` draws frames the way a bus carries them (each message at its DBC cycle
time); ``valid_payloads`` fills every signal with a random raw value in its valid range (the
rest random or J1939 "not available"); ``write_candump`` writes candump text byte-identical to
python-can's ``CanutilsLogWriter`` (a test checks that) but vectorised, so a 10-million-frame
benchmark log takes seconds rather than minutes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from canlog.frames import KIND_DATA, FrameBatch
from controller.layout import MessageLayout


def valid_payloads(
    msg: MessageLayout, n: int, rng: np.random.Generator, invalid_fraction: float = 0.0
) -> np.ndarray:
    """``(n, msg.length)`` payloads: every signal raw uniform in ``[0, max_valid_raw]``.

    A fraction of the signal values is replaced by any raw value (J1939 N/A, error...), so
    decoders see both data and indicators. Unused bits are 1s, as J1939 senders transmit them.
    """
    nbits = 8 * msg.length
    le = _ones_le(msg.unused_ones, msg.length, n)
    for s in msg.signals:
        raw = _uniform(rng, s.max_valid_raw if not s.signed else s.mask, n)
        if invalid_fraction > 0:
            wild = rng.random(n) < invalid_fraction
            raw[wild] = _uniform(rng, s.mask, int(wild.sum()))
        if s.little_endian:
            positions = [s.shift + k for k in range(s.length)]
        else:
            # bit k of the big-endian integer lives in byte length-1-k//8, bit k%8
            positions = [
                (msg.length - 1 - (s.shift + k) // 8) * 8 + (s.shift + k) % 8
                for k in range(s.length)
            ]
        for k, pos in enumerate(positions):
            bit = ((raw >> np.uint64(k)) & np.uint64(1)).astype(bool)
            byte, off = divmod(pos, 8)
            le[:, byte] = np.where(bit, le[:, byte] | (1 << off), le[:, byte] & ~np.uint8(1 << off))
    assert le.shape[1] * 8 == nbits
    return le


def _ones_le(unused: int, length: int, n: int) -> np.ndarray:
    row = np.frombuffer(unused.to_bytes(length, "little"), np.uint8)
    return np.tile(row, (n, 1)).copy()


def _uniform(rng: np.random.Generator, high: int, n: int) -> np.ndarray:
    """Uniform integers in [0, high] as uint64 (works for 64-bit highs)."""
    if high < 2**63 - 1:
        return rng.integers(0, high + 1, n, dtype=np.int64).astype(np.uint64)
    return rng.integers(0, 2**64 - 1, n, dtype=np.uint64, endpoint=True)


def random_frames(
    layouts: list[MessageLayout],
    n: int,
    seed: int = 0,
    start_s: float = 1_700_000_000.0,
    invalid_fraction: float = 0.05,
    random_sa: bool = False,
) -> FrameBatch:
    """``n`` frames of the layouts' messages (8 bytes or shorter only), in time order.

    Messages appear in proportion to 1/cycle time (100 ms if unknown). With ``random_sa``
    J1939 frames get random source addresses and priorities, as on a real truck bus.
    """
    rng = np.random.default_rng(seed)
    msgs = [m for m in layouts if m.length <= 8]
    weights = np.array([1.0 / (m.cycle_time_ms or 100) for m in msgs])
    which = rng.choice(len(msgs), size=n, p=weights / weights.sum())
    ids = np.zeros(n, np.uint32)
    ext = np.zeros(n, bool)
    length = np.zeros(n, np.uint8)
    data = np.full((n, 8), 0, np.uint8)
    for j, m in enumerate(msgs):
        rows = np.flatnonzero(which == j)
        if not rows.shape[0]:
            continue
        fid = np.full(rows.shape[0], m.frame_id, np.uint32)
        if random_sa and m.j1939:
            sa = rng.integers(0, 254, rows.shape[0], dtype=np.uint32)
            prio = rng.integers(0, 8, rows.shape[0], dtype=np.uint32)
            fid = (fid & np.uint32(0x03FFFF00)) | sa | (prio << np.uint32(26))
        ids[rows] = fid
        ext[rows] = m.is_extended
        length[rows] = m.length
        data[rows, : m.length] = valid_payloads(m, rows.shape[0], rng, invalid_fraction)
    # 1 us resolution, strictly increasing, ~ realistic bus load
    steps_us = rng.integers(50, 400, n)
    ts_us = int(start_s * 1_000_000) + np.cumsum(steps_us)
    return FrameBatch(
        timestamp_s=ts_us / 1e6,
        can_id=ids,
        is_extended=ext,
        length=length,
        data=data,
        kind=np.full(n, KIND_DATA, np.uint8),
        channel=np.zeros(n, np.uint16),
        channels=["can0"],
    )


_HEX = np.frombuffer(b"0123456789ABCDEF", np.uint8)


def candump_bytes(batch: FrameBatch, channel: str = "can0", suffix: str = " R") -> bytes:
    """candump text identical to python-can's ``CanutilsLogWriter`` for rx data frames.

    Timestamps must be whole microseconds (``%f`` prints 6 decimals) and non-decreasing.
    """
    n = len(batch)
    if n == 0:
        return b""
    us = np.rint(batch.timestamp_s * 1e6).astype(np.int64)
    sec, frac = np.divmod(us, 1_000_000)
    out_lines = []
    # group rows by line shape: seconds digits, ID width, data length
    sec_digits = np.char.str_len(np.char.mod("%d", sec[[0, -1]]))
    if sec_digits[0] != sec_digits[1]:
        raise ValueError("seconds change digit count within one batch; split it")
    nd = int(sec_digits[0])
    idw = np.where(batch.is_extended, 8, 3)
    pre = 1 + nd + 1 + 6 + 2 + len(channel) + 1
    total = pre + idw + 1 + 2 * batch.length.astype(np.int64) + len(suffix) + 1
    offsets = np.concatenate([[0], np.cumsum(total)])
    buf = np.zeros(int(offsets[-1]), np.uint8)
    start = offsets[:-1]
    buf[start] = ord("(")
    for k in range(nd):
        buf[start + 1 + k] = 48 + (sec // 10 ** (nd - 1 - k)) % 10
    buf[start + 1 + nd] = ord(".")
    for k in range(6):
        buf[start + 2 + nd + k] = 48 + (frac // 10 ** (5 - k)) % 10
    mid = np.frombuffer(f") {channel} ".encode(), np.uint8)
    for k, c in enumerate(mid):
        buf[start + 8 + nd + k] = c
    idpos = start + pre
    cid = batch.can_id.astype(np.int64)
    for w in (3, 8):
        rows = np.flatnonzero(idw == w)
        for k in range(w):
            buf[idpos[rows] + k] = _HEX[(cid[rows] >> (4 * (w - 1 - k))) & 15]
    hashpos = idpos + idw
    buf[hashpos] = ord("#")
    lengths = batch.length.astype(np.int64)
    for b in range(8):
        rows = np.flatnonzero(lengths > b)
        byte = batch.data[rows, b]
        buf[hashpos[rows] + 1 + 2 * b] = _HEX[byte >> 4]
        buf[hashpos[rows] + 2 + 2 * b] = _HEX[byte & 15]
    tail = np.frombuffer((suffix + "\n").encode(), np.uint8)
    tpos = hashpos + 1 + 2 * lengths
    for k, c in enumerate(tail):
        buf[tpos + k] = c
    out_lines.append(buf.tobytes())
    return b"".join(out_lines)


def write_candump(
    path: str | Path, layouts: list[MessageLayout], n: int, seed: int = 0, chunk: int = 1_000_000
) -> Path:
    """Write an ``n``-frame candump log of random frames in bounded memory."""
    path = Path(path)
    with open(path, "wb") as fh:
        done = 0
        part = 0
        t0 = 1_700_000_000.0
        while done < n:
            m = min(chunk, n - done)
            batch = random_frames(layouts, m, seed=seed + part, start_s=t0)
            fh.write(candump_bytes(batch))
            t0 = float(batch.timestamp_s[-1])
            done += m
            part += 1
    return path


def with_bam_traffic(
    batch: FrameBatch,
    layouts: list[MessageLayout],
    fraction: float,
    seed: int = 0,
    pgn_message: str = "EC1",
    senders: int = 200,
    concurrent: int = 20,
) -> FrameBatch:
    """``batch`` with J1939 BAM transfers mixed in, so that ``fraction`` of the frames are
    TP.CM / TP.DT: ``pgn_message``'s payloads from ``senders`` source addresses, ``concurrent``
    transfers interleaved at a time (a busy truck bus, or a flood when ``fraction`` is high).
    Timestamps are re-drawn strictly increasing over the merged frames."""
    from controller import j1939, tp

    rng = np.random.default_rng(seed)
    msg = next(m for m in layouts if m.name == pgn_message)
    per = 1 + (msg.length + 6) // 7
    n_total = round(len(batch) / (1 - fraction))
    transfers = (n_total - len(batch)) // per
    n_tp = transfers * per
    pgn = j1939.pgn_of(msg.frame_id)
    payload = np.full((transfers, per * 7), 0xFF, np.uint8)
    payload[:, : msg.length] = valid_payloads(msg, transfers, rng)
    sa = (np.arange(transfers) % senders).astype(np.uint32)
    data = np.zeros((transfers, per, 8), np.uint8)
    data[:, 0] = [tp.CONTROL_BAM, msg.length & 0xFF, msg.length >> 8, per - 1, 0xFF,
                  pgn & 0xFF, (pgn >> 8) & 0xFF, pgn >> 16]  # fmt: skip
    data[:, 1:, 0] = np.arange(1, per, dtype=np.uint8)
    data[:, 1:, 1:] = payload[:, : (per - 1) * 7].reshape(transfers, per - 1, 7)
    ids = np.empty((transfers, per), np.uint32)
    ids[:, 0] = j1939.frame_id(7, tp.PGN_TP_CM, 0, 0xFF)
    ids[:, 1:] = j1939.frame_id(7, tp.PGN_TP_DT, 0, 0xFF)
    ids |= sa[:, None]
    # transfer j is the (j // concurrent)-th of stream j % concurrent; streams interleave
    j = np.arange(transfers)[:, None]
    f = np.arange(per)[None, :]
    order = np.argsort((((j // concurrent) * per + f) * concurrent + j % concurrent).reshape(-1))
    tp_ids = ids.reshape(-1)[order]
    tp_data = data.reshape(-1, 8)[order]
    n = len(batch) + n_tp
    is_tp = np.zeros(n, bool)
    is_tp[np.sort(rng.choice(n, n_tp, replace=False))] = True
    out_ids = np.empty(n, np.uint32)
    out_ext = np.empty(n, bool)
    out_len = np.empty(n, np.uint8)
    out_data = np.empty((n, 8), np.uint8)
    out_ids[is_tp], out_ids[~is_tp] = tp_ids, batch.can_id
    out_ext[is_tp], out_ext[~is_tp] = True, batch.is_extended
    out_len[is_tp], out_len[~is_tp] = 8, batch.length
    out_data[is_tp], out_data[~is_tp] = tp_data, batch.data
    steps_us = rng.integers(30, 250, n)
    ts_us = round(float(batch.timestamp_s[0]) * 1e6) + np.cumsum(steps_us)
    return FrameBatch(
        timestamp_s=ts_us / 1e6,
        can_id=out_ids,
        is_extended=out_ext,
        length=out_len,
        data=out_data,
        kind=np.full(n, KIND_DATA, np.uint8),
        channel=np.zeros(n, np.uint16),
        channels=["can0"],
    )


def malformed_lines(text: bytes, every: int, payload_bytes: int = 39) -> tuple[bytes, int]:
    """candump text with every ``every``-th line's payload replaced by ``payload_bytes``
    bytes (no CAN frame has 39): the lines a broken logger or a bad conversion leaves.
    Returns (text, number of lines replaced)."""
    lines = text.split(b"\n")
    tail = lines.pop() if lines and not lines[-1] else None
    bad = b"AB" * payload_bytes
    count = 0
    for i in range(0, len(lines), every):
        line = lines[i]
        h = line.find(b"#")
        suffix = line[-2:] if line[-2:] in (b" R", b" T") else b""
        lines[i] = line[: h + 1] + bad + suffix
        count += 1
    if tail is not None:
        lines.append(tail)
    return b"\n".join(lines), count


def write_candump_mix(
    path: str | Path,
    layouts: list[MessageLayout],
    n: int,
    seed: int = 0,
    malformed_every: int = 0,
    tp_fraction: float = 0.0,
    chunk: int = 1_000_000,
) -> dict:
    """Like :func:`write_candump`, optionally with malformed lines (every
    ``malformed_every``-th) and BAM traffic (``tp_fraction`` of the frames). Returns counts:
    {"records", "malformed", "tp_frames"}."""
    path = Path(path)
    counts = {"records": 0, "malformed": 0, "tp_frames": 0}
    with open(path, "wb") as fh:
        done = part = 0
        t0 = 1_700_000_000.0
        while done < n:
            m = min(chunk, n - done)
            base = random_frames(layouts, int(m * (1 - tp_fraction)), seed=seed + part, start_s=t0)
            if not len(base):
                break
            batch = base
            if tp_fraction > 0:
                batch = with_bam_traffic(base, layouts, tp_fraction, seed=seed + part)
                counts["tp_frames"] += len(batch) - len(base)
            text = candump_bytes(batch)
            if malformed_every:
                text, bad = malformed_lines(text, malformed_every)
                counts["malformed"] += bad
            fh.write(text)
            t0 = float(batch.timestamp_s[-1])
            done += len(batch)
            counts["records"] += len(batch)
            part += 1
    return counts
