"""J1939-21 transport protocol, broadcast (BAM) only: how EC1's 40 bytes cross an 8-byte bus.

A BAM transfer is one TP.CM frame (control byte 32, total size, packet count, PGN) followed by
TP.DT frames numbered 1..n with 7 data bytes each, the last padded with 0xFF. Receivers give up
on a transfer when packets stop for more than T1 = 750 ms, when a packet comes out of sequence,
or when the same sender starts a new BAM; each of these is counted, never silently dropped.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from controller import j1939

PGN_TP_CM = 0xEC00
PGN_TP_DT = 0xEB00
CONTROL_BAM = 32
T1_S = 0.750


def bam_frames(
    pgn: int, payload: bytes, source_address: int, priority: int = 7
) -> list[tuple[int, bytes]]:
    """The (can_id, data) frames of one BAM transfer, in sending order."""
    size = len(payload)
    if not 9 <= size <= 1785:
        raise ValueError(f"BAM payload must be 9..1785 bytes, not {size}")
    packets = (size + 6) // 7
    cm = bytes(
        [
            CONTROL_BAM,
            size & 0xFF,
            size >> 8,
            packets,
            0xFF,
            pgn & 0xFF,
            (pgn >> 8) & 0xFF,
            pgn >> 16,
        ]
    )
    frames = [(j1939.frame_id(priority, PGN_TP_CM, source_address, j1939.SA_GLOBAL), cm)]
    dt_id = j1939.frame_id(priority, PGN_TP_DT, source_address, j1939.SA_GLOBAL)
    for seq in range(1, packets + 1):
        chunk = payload[(seq - 1) * 7 : seq * 7]
        frames.append((dt_id, bytes([seq]) + chunk + b"\xff" * (7 - len(chunk))))
    return frames


@dataclass
class _Transfer:
    pgn: int
    size: int
    packets: int
    started_s: float
    last_s: float
    next_seq: int = 1
    data: bytearray = field(default_factory=bytearray)


@dataclass
class BamStats:
    completed: Counter = field(default_factory=Counter)
    aborted: Counter = field(default_factory=Counter)
    """Reason -> count: timeout, out_of_sequence, restarted, unexpected_dt, bad_cm."""


class BamReassembler:
    """Feed every TP.CM / TP.DT frame; returns ``(pgn, source_address, payload)`` when complete."""

    def __init__(self) -> None:
        self._open: dict[int, _Transfer] = {}
        self.stats = BamStats()

    @staticmethod
    def is_tp(can_id: int) -> bool:
        pf = (can_id >> 16) & 0xFF
        return pf in (0xEC, 0xEB)

    def expire(self, now_s: float) -> None:
        for sa, t in list(self._open.items()):
            if now_s - t.last_s > T1_S:
                self.stats.aborted["timeout"] += 1
                del self._open[sa]

    def feed(self, can_id: int, data: bytes, now_s: float) -> tuple[int, int, bytes] | None:
        self.expire(now_s)
        sa = can_id & 0xFF
        pf = (can_id >> 16) & 0xFF
        if len(data) != 8:
            self.stats.aborted["bad_length"] += 1
            return None
        if pf == 0xEC:
            if data[0] != CONTROL_BAM:
                return None  # RTS/CTS connection mode is not used on this bus
            size = data[1] | (data[2] << 8)
            packets = data[3]
            if packets != (size + 6) // 7 or size < 9:
                self.stats.aborted["bad_cm"] += 1
                return None
            if sa in self._open:
                self.stats.aborted["restarted"] += 1
            pgn = data[5] | (data[6] << 8) | (data[7] << 16)
            self._open[sa] = _Transfer(pgn, size, packets, now_s, now_s)
            return None
        t = self._open.get(sa)
        if t is None:
            self.stats.aborted["unexpected_dt"] += 1
            return None
        if data[0] != t.next_seq:
            self.stats.aborted["out_of_sequence"] += 1
            del self._open[sa]
            return None
        t.data += data[1:]
        t.next_seq += 1
        t.last_s = now_s
        if t.next_seq > t.packets:
            del self._open[sa]
            self.stats.completed[t.pgn] += 1
            return t.pgn, sa, bytes(t.data[: t.size])
        return None
