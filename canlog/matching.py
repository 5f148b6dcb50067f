"""Which DBC message does each frame belong to: exact IDs, PGN, or PGN + source address.

J1939 DBCs store one concrete 29-bit ID per parameter group (often with a placeholder source
address 0xFE), while a truck's log carries the same PGN from whatever address the ECU
claimed. Matching by PGN (``j1939.pgn_key``: priority, SA and the DA of PDU1 ignored) is what
J1939 tools do and the default here for J1939 messages; ``pgn-sa`` keeps the source address,
``id`` is cantools' exact-ID behaviour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from canlog.frames import KIND_DATA, FrameBatch
from controller import j1939
from controller.layout import MessageLayout

MATCH_MODES = ("pgn", "pgn-sa", "id")

#: match result for frames that are not data frames (remote / error)
NOT_DATA = -2
#: match result for data frames no message claims
UNKNOWN = -1


@dataclass
class MatchPlan:
    """How each message is keyed; ``notes`` explains any adjustment (shared PGNs...)."""

    mode: str
    exact: dict[int, int] = field(default_factory=dict)  # (ext << 32 | id) -> message index
    pgn_sa: dict[int, int] = field(default_factory=dict)  # id & 0x03FFFFFF -> index
    pgn: dict[int, int] = field(default_factory=dict)  # pgn_key(id) -> index, -3: ambiguous
    notes: list[str] = field(default_factory=list)


AMBIGUOUS = -3


def default_mode(layouts: list[MessageLayout]) -> str:
    """``pgn`` when the DBC has J1939 parameter groups, else ``id``."""
    return "pgn" if any(m.j1939 for m in layouts) else "id"


def plan(layouts: list[MessageLayout], mode: str) -> MatchPlan:
    if mode not in MATCH_MODES:
        raise ValueError(f"match mode {mode!r} is not one of {', '.join(MATCH_MODES)}")
    p = MatchPlan(mode)
    by_pgn: dict[int, list[int]] = {}
    for i, m in enumerate(layouts):
        if mode != "id" and m.j1939:
            if mode == "pgn":
                by_pgn.setdefault(j1939.pgn_key(m.frame_id), []).append(i)
            else:
                _put(p.pgn_sa, m.frame_id & j1939.PRIORITY_FREE_MASK, i, layouts, p.notes)
        else:
            _put(p.exact, (int(m.is_extended) << 32) | m.frame_id, i, layouts, p.notes)
    for key, members in by_pgn.items():
        if len(members) == 1:
            p.pgn[key] = members[0]
            continue
        names = ", ".join(layouts[i].name for i in members)
        p.notes.append(
            f"PGN 0x{j1939.pgn_of(layouts[members[0]].frame_id):05X} is defined by several "
            f"messages ({names}): those are matched by PGN + source address"
        )
        p.pgn[key] = AMBIGUOUS
        for i in members:
            _put(p.pgn_sa, layouts[i].frame_id & j1939.PRIORITY_FREE_MASK, i, layouts, p.notes)
    return p


def _put(table: dict[int, int], key: int, index: int, layouts, notes: list[str]) -> None:
    if key in table:
        notes.append(
            f"{layouts[index].name} has the same match key as {layouts[table[key]].name}: "
            f"frames go to {layouts[table[key]].name}"
        )
        return
    table[key] = index


class _Lookup:
    """Sorted-key table for vectorised look-ups (``searchsorted``)."""

    def __init__(self, table: dict[int, int]) -> None:
        self.empty = not table
        keys = np.array(sorted(table), np.uint64)
        vals = np.array([table[int(k)] for k in keys], np.int32)
        self.keys, self.vals = keys, vals

    def __call__(self, key: np.ndarray) -> np.ndarray:
        out = np.full(key.shape[0], UNKNOWN, np.int32)
        if self.empty or not key.shape[0]:
            return out
        pos = np.searchsorted(self.keys, key)
        pos = np.minimum(pos, self.keys.shape[0] - 1)
        hit = self.keys[pos] == key
        out[hit] = self.vals[pos[hit]]
        return out


class Matcher:
    """Vectorised frame -> message index (``UNKNOWN`` / ``NOT_DATA`` otherwise)."""

    def __init__(self, layouts: list[MessageLayout], mode: str) -> None:
        self.layouts = layouts
        self.plan = plan(layouts, mode)
        self._exact = _Lookup(self.plan.exact)
        self._pgn_sa = _Lookup(self.plan.pgn_sa)
        # PGN keys are (id & 0x03FFFF00) or (id & 0x03FF0000): index a dense table by key >> 8
        self._pgn_dense = None
        if self.plan.pgn:
            dense = np.full(1 << 18, UNKNOWN, np.int32)
            for key, idx in self.plan.pgn.items():
                dense[key >> 8] = idx
            self._pgn_dense = dense

    def match(self, batch: FrameBatch) -> np.ndarray:
        n = len(batch)
        cid = batch.can_id
        ext = batch.is_extended
        all_ext = bool(ext.all())
        out = None
        if not self._exact.empty:
            key = cid.astype(np.uint64) | (ext.astype(np.uint64) << np.uint64(32))
            out = self._exact(key)
        if self._pgn_dense is not None:
            todo = ext if out is None else ext & (out == UNKNOWN)
            rows = None if (out is None and all_ext) else np.flatnonzero(todo)
            sub = cid if rows is None else cid[rows]
            # PGN key >> 8: PDU2 keeps PF and PS, PDU1 (PF < 240) drops the destination
            k = (sub >> np.uint32(8)) & np.uint32(0x3FFFF)
            pdu1 = (k & np.uint32(0xFF00)) < np.uint32(0xF000)
            k = np.where(pdu1, k & np.uint32(0x3FF00), k)
            got = self._pgn_dense[k]
            if rows is None:
                out = got
            else:
                if out is None:
                    out = np.full(n, UNKNOWN, np.int32)
                out[rows] = got
        if out is None:
            out = np.full(n, UNKNOWN, np.int32)
        if not self._pgn_sa.empty:
            # pgn mode: only PGNs shared by several messages; pgn-sa mode: every extended frame
            todo = (out == AMBIGUOUS) if self._pgn_dense is not None else ext & (out == UNKNOWN)
            rows = np.flatnonzero(todo)
            if rows.shape[0]:
                key = cid[rows].astype(np.uint64) & np.uint64(j1939.PRIORITY_FREE_MASK)
                got = self._pgn_sa(key)
                out[rows] = np.where(got == UNKNOWN, out[rows], got)
        if self.plan.pgn and AMBIGUOUS in self.plan.pgn.values():
            out[out == AMBIGUOUS] = UNKNOWN
        not_data = batch.kind != KIND_DATA
        if not_data.any():
            out[not_data] = NOT_DATA
        return out
