"""Decoded rows of one message: numpy columns plus validity masks (null = not data).

This is what sinks write and what the in-memory API returns. A signal value is ``(values,
valid)``: ``valid`` is None when every value is data, else a bool mask (False = J1939 not
available / error / reserved: null in Parquet and CSV, NaN from :meth:`MessageTable.as_float`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MessageChunk:
    name: str
    timestamp_s: np.ndarray
    source_address: np.ndarray | None
    destination_address: np.ndarray | None
    columns: dict[str, tuple[np.ndarray, np.ndarray | None]]

    def __len__(self) -> int:
        return int(self.timestamp_s.shape[0])


@dataclass
class MessageTable:
    """All decoded rows of one message (in-memory API)."""

    name: str
    timestamp_s: np.ndarray
    source_address: np.ndarray | None
    destination_address: np.ndarray | None
    columns: dict[str, tuple[np.ndarray, np.ndarray | None]]
    units: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.timestamp_s.shape[0])

    def values(self, signal: str) -> np.ndarray:
        return self.columns[signal][0]

    def valid(self, signal: str) -> np.ndarray:
        values, ok = self.columns[signal]
        return np.ones(values.shape[0], bool) if ok is None else ok

    def as_float(self, signal: str) -> np.ndarray:
        """float64 values with NaN where the value is not data."""
        values, ok = self.columns[signal]
        out = values.astype(np.float64)
        if ok is not None:
            out[~ok] = np.nan
        return out

    @staticmethod
    def concat(name: str, chunks: list[MessageChunk], units: dict[str, str]) -> MessageTable:
        def cat(arrs):
            return np.concatenate(arrs) if arrs else np.zeros(0)

        sa = [c.source_address for c in chunks]
        da = [c.destination_address for c in chunks]
        cols: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        if chunks:
            for sig in chunks[0].columns:
                vals = [c.columns[sig][0] for c in chunks]
                masks = [c.columns[sig][1] for c in chunks]
                if all(m is None for m in masks):
                    ok = None
                else:
                    ok = np.concatenate(
                        [np.ones(v.shape[0], bool) if m is None else m for v, m in zip(vals, masks)]
                    )
                cols[sig] = (np.concatenate(vals), ok)
        return MessageTable(
            name=name,
            timestamp_s=cat([c.timestamp_s for c in chunks]),
            source_address=cat(sa) if chunks and sa[0] is not None else None,
            destination_address=cat(da) if chunks and da[0] is not None else None,
            columns=cols,
            units=units,
        )
