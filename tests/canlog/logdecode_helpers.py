"""Helpers for the log decoder tests: python-can messages and writers."""

from __future__ import annotations

import can


def to_messages(batch, channel=0) -> list[can.Message]:
    """python-can Messages of a synthetic FrameBatch (classic data frames)."""
    out = []
    ts = batch.timestamp_s.tolist()
    ids = batch.can_id.tolist()
    ext = batch.is_extended.tolist()
    lengths = batch.length.tolist()
    data = batch.data
    for i in range(len(batch)):
        out.append(
            can.Message(
                timestamp=ts[i],
                arbitration_id=ids[i],
                is_extended_id=ext[i],
                data=data[i, : lengths[i]].tobytes(),
                channel=channel,
            )
        )
    return out


def write_log(path, messages, **kwargs) -> None:
    """Write with python-can's writer for the path's suffix (.log .asc .blf .trc .csv [.gz])."""
    with can.Logger(str(path), **kwargs) as w:
        for m in messages:
            w.on_message_received(m)
