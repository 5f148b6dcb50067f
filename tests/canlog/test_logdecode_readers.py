"""Every input format reads the same frames as python-can's reader for it (the reference).

Each log is written by python-can's own writer (``.blf.gz`` by compressing a ``.blf``, which
python-can refuses to write) and read both by ``can.LogReader`` and by the decoder's readers.
"""

from __future__ import annotations

import gzip
import shutil

import can
import numpy as np
import pytest
from logdecode_helpers import to_messages, write_log

from canlog import sources
from canlog.frames import KIND_ERROR, KIND_REMOTE, concat_batches


def read_ours(path, chunk_bytes=1 << 16, **kw):
    return concat_batches([w() for w in sources.work_items(path, chunk_bytes, **kw)])


def special_messages(with_fd: bool) -> list[can.Message]:
    out = [
        can.Message(
            timestamp=1700000001.25,
            arbitration_id=0x123,
            is_extended_id=False,
            data=b"\x01\x02\x03",
            channel=1,
        ),
        can.Message(
            timestamp=1700000001.5, arbitration_id=0x7FF, is_extended_id=False, data=b"", channel=0
        ),
        can.Message(
            timestamp=1700000001.75,
            arbitration_id=0x18EA00FE,
            is_extended_id=True,
            data=b"\xe3\xfe\x00",
            channel=0,
            is_rx=False,
        ),
        can.Message(
            timestamp=1700000002.0,
            arbitration_id=0x0CF00400,
            is_extended_id=True,
            is_remote_frame=True,
            dlc=8,
            channel=0,
        ),
        can.Message(timestamp=1700000002.25, is_error_frame=True, channel=0),
    ]
    if with_fd:
        out.append(
            can.Message(
                timestamp=1700000002.5,
                arbitration_id=0x18FEF100,
                is_extended_id=True,
                is_fd=True,
                bitrate_switch=True,
                data=bytes(range(48)),
                channel=0,
            )
        )
    return out


FORMATS = [
    ".log",
    ".log.gz",
    ".asc",
    ".asc.gz",
    ".blf",
    ".blf.gz",
    ".trc",
    ".trc.gz",
    ".csv",
    ".csv.gz",
]


@pytest.mark.parametrize("suffix", FORMATS)
def test_same_frames_as_python_can(tmp_path, frames_10k, suffix) -> None:
    fmt = suffix.split(".")[1]
    msgs = to_messages(frames_10k)
    specials = special_messages(with_fd=fmt in ("log", "asc", "blf"))
    if fmt == "trc":
        specials = specials[:3]  # python-can's TRC writer logs data frames only
    if fmt == "csv":
        specials = [m for m in specials if not m.is_fd]
    # specials go after the bulk so python-can's writers keep timestamps monotonic
    t_end = msgs[-1].timestamp
    for k, m in enumerate(specials):
        m.timestamp = t_end + 0.001 * (k + 1)
    msgs += specials
    path = tmp_path / f"run{suffix}"
    if suffix == ".blf.gz":
        plain = tmp_path / "run.blf"
        write_log(plain, msgs)
        with open(plain, "rb") as src, gzip.open(path, "wb") as dst:
            shutil.copyfileobj(src, dst)
    else:
        write_log(path, msgs)
    ref = list(can.LogReader(str(path)))
    ours = read_ours(path)
    assert ours.bad == []
    assert len(ours) == len(ref) >= len(msgs) - 1
    assert (ours.timestamp_s == np.array([m.timestamp for m in ref])).all()
    for i, m in enumerate(ref):
        if m.is_error_frame:
            assert ours.kind[i] == KIND_ERROR
            continue
        assert ours.can_id[i] == m.arbitration_id
        assert bool(ours.is_extended[i]) == m.is_extended_id
        assert (ours.kind[i] == KIND_REMOTE) == m.is_remote_frame
        if not m.is_remote_frame:
            assert ours.data[i, : ours.length[i]].tobytes() == bytes(m.data)
            assert ours.length[i] == len(m.data)
        if fmt in ("log", "asc", "blf"):
            assert ours.channels[ours.channel[i]] == str(m.channel)


def test_candump_line_shapes(tmp_path) -> None:
    """CRLF, blank lines, relative timestamps changing width, lower-case hex, FD, two buses."""
    text = (
        "(0.000000) can0 123#DEADBEEF\r\n"
        "\n"
        "(9.999999) can1 18fef100#0102030405060708 T\r\n"
        "(10.000001) can0 18FEF100##1" + "AB" * 12 + "\n"
        "  (11.5) vcan0 7FF#R\n"
        "(12.25) can0 1ABCDEF0#\n"
    )
    path = tmp_path / "shapes.log"
    path.write_bytes(text.encode())
    ours = read_ours(path)
    ref = list(can.LogReader(str(path)))
    assert ours.bad == [] and len(ours) == len(ref) == 5
    for i, m in enumerate(ref):
        assert ours.timestamp_s[i] == m.timestamp
        assert ours.can_id[i] == m.arbitration_id
        assert ours.channels[ours.channel[i]] == m.channel
        if not m.is_remote_frame:
            assert ours.data[i, : ours.length[i]].tobytes() == bytes(m.data)
    assert ours.kind[3] == KIND_REMOTE


def test_asc_absolute_timestamps(tmp_path, frames_10k) -> None:
    path = tmp_path / "abs.asc"
    write_log(path, to_messages(frames_10k)[:500])
    ref = list(can.ASCReader(str(path), relative_timestamp=False))
    ours = read_ours(path, asc_absolute=True)
    assert (ours.timestamp_s == np.array([m.timestamp for m in ref])).all()
    assert ours.timestamp_s[0] > 1e9


def test_candump_timestamps_crossing_digit_prefixes(tmp_path) -> None:
    """Seconds whose leading digits change inside one chunk (the uint64 prefix shortcut)."""
    stamps = [
        1699999999.999998,
        1699999999.999999,
        1700000000.0,
        1700000000.000001,
        1799999999.5,
        999999999.25,
        1000000000.75,
        12345678901.125,
    ]
    msgs = [
        can.Message(timestamp=t, arbitration_id=0x18FEF100, data=b"\x01" * 8, channel=0)
        for t in stamps
    ]
    path = tmp_path / "cross.log"
    # python-can's writer clamps decreasing timestamps: write the lines directly instead
    path.write_text("".join(f"({m.timestamp:f}) can0 18FEF100#0101010101010101\n" for m in msgs))
    ours = read_ours(path)
    assert ours.timestamp_s.tolist() == [m.timestamp for m in can.LogReader(str(path))]
