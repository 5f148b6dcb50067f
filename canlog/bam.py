"""J1939 BAM reassembly for whole chunks of TP.CM / TP.DT frames (one compiled loop).

The same state machine as ``controller.tp.BamReassembler`` (which the controller uses frame by
frame), run over arrays: a log that is 30 % transport traffic, or a flood of BAMs from hundreds
of source addresses, costs a few nanoseconds per frame instead of a Python call. A test feeds
the same frames to both and requires the same transfers and the same counts.

The loop is plain Python on numpy arrays; numba compiles it (``cache=True``: compiled once per
machine, later runs load it in milliseconds) when a chunk has enough transport frames to be
worth it, so logs with little transport traffic never import numba. numba caches next to this
file when that is writable, else in the user's cache directory (``NUMBA_CACHE_DIR`` overrides).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from controller import tp

#: abort reasons, in the order of the kernel's counters (names as BamReassembler's)
REASONS = ("timeout", "out_of_sequence", "restarted", "unexpected_dt", "bad_cm", "bad_length")
_TIMEOUT, _OUT_OF_SEQ, _RESTARTED, _UNEXPECTED, _BAD_CM, _BAD_LEN = range(6)
#: counter index: TP.CM to global that are not BAM (RTS/CTS control bytes): ignored, counted
_NOT_BAM = 6
MAX_PAYLOAD = 255 * 7
_T1 = tp.T1_S
_CONTROL_BAM = tp.CONTROL_BAM
#: Compile the loop (importing numba and loading the cached kernel: ~0.7 s of CPU) only for
#: runs expected to carry at least this many transport frames; uncompiled the loop costs
#: ~7 us per frame, compiled ~0.06 us, so below ~100k frames plain Python is cheaper.
JIT_MIN_FRAMES = 100_000


def _kernel(
    ts, ids, lengths, data,  # the chunk's TP frames (data: (n, 8) uint8)
    is_open, pgn, size, packets, next_seq, last_s, buf, priority, counters, min_last,
    out_t, out_id, out_pgn, out_len, out_data,
):  # fmt: skip
    """Feed frames in order; returns the number of completed transfers written to ``out_*``.

    Exactly ``BamReassembler.feed`` per frame (expiry of every open transfer first, then the
    frame), with Transport's priority tracking: the priority of a sender's last TP.CM.
    """
    t1 = _T1
    done = 0
    for i in range(ts.shape[0]):
        now = ts[i]
        cid = ids[i]
        sa = cid & 0xFF
        pf = (cid >> 16) & 0xFF
        if pf == 0xEC:
            priority[sa] = (cid >> 26) & 7
        # expire: some open transfer has now - last > T1 iff the oldest one has
        if now - min_last[0] > t1:
            oldest = np.inf
            for k in range(256):
                if is_open[k]:
                    if now - last_s[k] > t1:
                        counters[_TIMEOUT] += 1
                        is_open[k] = 0
                    elif last_s[k] < oldest:
                        oldest = last_s[k]
            min_last[0] = oldest
        if lengths[i] != 8:
            counters[_BAD_LEN] += 1
            continue
        if pf == 0xEC:
            if data[i, 0] != _CONTROL_BAM:
                counters[_NOT_BAM] += 1
                continue
            sz = np.int64(data[i, 1]) | (np.int64(data[i, 2]) << 8)
            n_pk = np.int64(data[i, 3])
            if n_pk != (sz + 6) // 7 or sz < 9:
                counters[_BAD_CM] += 1
                continue
            if is_open[sa]:
                counters[_RESTARTED] += 1
            is_open[sa] = 1
            pgn[sa] = (
                np.int64(data[i, 5]) | (np.int64(data[i, 6]) << 8) | (np.int64(data[i, 7]) << 16)
            )
            size[sa] = sz
            packets[sa] = n_pk
            next_seq[sa] = 1
            last_s[sa] = now
            if now < min_last[0]:
                min_last[0] = now
            continue
        if not is_open[sa]:
            counters[_UNEXPECTED] += 1
            continue
        seq = np.int64(data[i, 0])
        if seq != next_seq[sa]:
            counters[_OUT_OF_SEQ] += 1
            is_open[sa] = 0
            continue
        base = (seq - 1) * 7
        for b in range(7):
            buf[sa, base + b] = data[i, 1 + b]
        next_seq[sa] = seq + 1
        last_s[sa] = now
        if now < min_last[0]:
            min_last[0] = now
        if seq + 1 > packets[sa]:
            is_open[sa] = 0
            p = pgn[sa]
            out_t[done] = now
            out_pgn[done] = p
            out_len[done] = size[sa]
            pr = priority[sa] if priority[sa] >= 0 else 6
            if p <= 0x3FFFF:
                if ((p >> 8) & 0xFF) < 240:
                    p = (p & 0x3FF00) | 0xFF  # PDU1: to global
                out_id[done] = (pr << 26) | (p << 8) | sa
            else:
                out_id[done] = 0xFFFFFFFF  # not a PGN: no frame can carry it
            n_copy = min(size[sa], out_data.shape[1])
            for b in range(n_copy):
                out_data[done, b] = buf[sa, b]
            done += 1
    return done


_jitted = None


def _compiled():
    global _jitted
    if _jitted is None:
        import numba

        try:
            _jitted = numba.njit(cache=True, nogil=True)(_kernel)
        except RuntimeError:  # no writable cache location: compile every run instead
            _jitted = numba.njit(cache=False, nogil=True)(_kernel)
    return _jitted


class BamState:
    """Open transfers and counts across chunks and files (one per decode run)."""

    def __init__(self) -> None:
        self.is_open = np.zeros(256, np.uint8)
        self.pgn = np.zeros(256, np.int64)
        self.size = np.zeros(256, np.int64)
        self.packets = np.zeros(256, np.int64)
        self.next_seq = np.zeros(256, np.int64)
        self.last_s = np.zeros(256, np.float64)
        self.buf = np.zeros((256, MAX_PAYLOAD), np.uint8)
        self.priority = np.full(256, -1, np.int64)
        self.counters = np.zeros(len(REASONS) + 1, np.int64)
        self.min_last = np.full(1, np.inf)
        self.completed: Counter = Counter()
        self.unusable_pgn = 0
        self.frames = 0
        self.use_jit: bool | None = None

    def feed(self, ts, ids, lengths, data, width: int = 64, expected: int | None = None):
        """Reassemble; returns (t, can_id, length, data (m, width)) of completed transfers.

        ``expected``: transport frames the whole run is expected to carry (decides, once,
        whether to compile the loop; default: this chunk's). Transfers whose PGN does not fit
        18 bits are counted (``unusable_pgn``), not returned.
        """
        n = ts.shape[0]
        self.frames += n
        cap = n // 2 + 1
        out_t = np.zeros(cap, np.float64)
        out_id = np.zeros(cap, np.uint32)
        out_pgn = np.zeros(cap, np.int64)
        out_len = np.zeros(cap, np.int64)
        out_data = np.zeros((cap, width), np.uint8)
        if self.use_jit is None:
            self.use_jit = _jitted is not None or (expected or n) >= JIT_MIN_FRAMES
        fn = _compiled() if self.use_jit else _kernel
        done = fn(
            np.ascontiguousarray(ts, np.float64),
            np.ascontiguousarray(ids, np.int64),
            np.ascontiguousarray(lengths, np.int64),
            np.ascontiguousarray(data[:, :8], np.uint8),
            self.is_open, self.pgn, self.size, self.packets, self.next_seq, self.last_s,
            self.buf, self.priority, self.counters, self.min_last,
            out_t, out_id, out_pgn, out_len, out_data,
        )  # fmt: skip
        if done:
            pgns, counts = np.unique(out_pgn[:done], return_counts=True)
            self.completed.update(dict(zip(pgns.tolist(), counts.tolist())))
        good = np.flatnonzero(out_id[:done] != 0xFFFFFFFF)
        self.unusable_pgn += done - good.shape[0]
        return out_t[good], out_id[good], out_len[good], out_data[good]

    def finish(self) -> None:
        """End of the stream: transfers still open are given up (timeout), as T1 would."""
        self.counters[_TIMEOUT] += int(self.is_open.sum())
        self.is_open[:] = 0
        self.min_last[0] = np.inf

    @property
    def aborted(self) -> Counter:
        return Counter({r: int(c) for r, c in zip(REASONS, self.counters.tolist()) if c})

    @property
    def not_bam(self) -> int:
        return int(self.counters[_NOT_BAM])
