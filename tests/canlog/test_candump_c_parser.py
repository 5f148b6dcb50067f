"""The C candump parser (canlog/cparse.py) against the numpy path: the same batches, byte for
byte, on clean, malformed, BAM and hand-made dirty logs; decoding without it."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from canlog import candump, cparse, synth
from canlog.sources import text_chunks

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(
    cparse.library() is None,
    reason="C parser off (ECOSHIFT_NO_C_PARSE) or no compiler: numpy path only",
)

COLUMNS = ("timestamp_s", "can_id", "is_extended", "length", "data", "kind", "channel")


def _parse(buf: bytes, c_path: bool, monkeypatch):
    if c_path:
        monkeypatch.delenv("ECOSHIFT_NO_C_PARSE", raising=False)
    else:
        monkeypatch.setenv("ECOSHIFT_NO_C_PARSE", "1")
    try:
        return candump.parse_chunk(buf, "x.log", 1)
    finally:
        monkeypatch.delenv("ECOSHIFT_NO_C_PARSE", raising=False)


def _blocks(batch):
    return [(b.path, b.lines.tolist(), b.reason, b.texts) for b in batch.bad_blocks]


def assert_same(buf: bytes, monkeypatch):
    """Parse ``buf`` both ways; every array, name list and bad record must be identical."""
    c = _parse(buf, True, monkeypatch)
    ref = _parse(buf, False, monkeypatch)
    for name in COLUMNS:
        a, b = getattr(c, name), getattr(ref, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert np.array_equal(a, b), name
    assert c.timestamp_s.tobytes() == ref.timestamp_s.tobytes()  # bit for bit (and -0.0)
    assert c.channels == ref.channels
    assert c.bad == ref.bad
    assert _blocks(c) == _blocks(ref)
    assert (c.records, c.skipped_records, c.source_bytes) == (
        ref.records,
        ref.skipped_records,
        ref.source_bytes,
    )
    return c


def _chunks(buf: bytes, size: int) -> list[bytes]:
    return [bytes(m) for m in text_chunks(io.BytesIO(buf), size)]


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"malformed_every": 20}, {"tp_fraction": 0.3}],
    ids=["clean", "malformed", "bam"],
)
def test_synth_logs_identical(tmp_path, project_layouts, monkeypatch, kwargs) -> None:
    path = tmp_path / "mix.log"
    counts = synth.write_candump_mix(path, project_layouts, 30_000, seed=3, **kwargs)
    buf = path.read_bytes()
    whole = assert_same(buf, monkeypatch)
    assert len(whole) == counts["records"] - counts["malformed"]
    assert whole.bad_count == counts["malformed"]
    for part in _chunks(buf, 200_000):
        assert_same(part, monkeypatch)


def test_clean_chunk_is_parsed_by_c_alone(tmp_path, project_layouts) -> None:
    path = tmp_path / "clean.log"
    synth.write_candump_mix(path, project_layouts, 5_000, seed=1)
    got = cparse.parse(np.frombuffer(path.read_bytes(), np.uint8))
    assert got is not None and got.rejected == 0 and got.nlines == 5_000


DIRTY = [
    b"(1700000000.000100) can0 123#1122334455667788",
    b"(1700000000.000200) can0 18FEF100#0102030405060708 R",
    b"(1700000000.000300) can1 1abc#11",
    b"(1700000000.000400) vcan0 7ff#\r",
    b"(1700000000.000500) can0 abc#deadbeef",
    b"(1700000000.000600) can0 00000123#11 T",
    b"(1700000000.000610) can0 00000123#11 t",
    b"(1700000000.000620) can0 00000123#11 r",
    b"(1700000000.000700) can0  123#11",
    b"(1700000000.000710) can0 123#11 ",
    b"(1700000000.000800) can0 0123#11",
    b"(1700000000.000900) can0 123##0112233",
    b"(1700000000.001000) can0 18FEF100##1" + b"AB" * 64,
    b"(1700000000.001050) can0 18FEF100##G11",
    b"(1700000000.001100) can0 123#R",
    b"(1700000000.001200) can0 123#r8",
    b"(1700000000.001300) can0 123#R8 R",
    b"(1700000000.001310) can0 123#Rx",
    b"(1700000000.001400) can0 20000080#0004000000000000",
    b"(1700000000.001500) can0 A0000080#00",
    b"(1700000000.001510) can0 FFFFFFFF#",
    b"(1700000000.001520) can0 FFF#11",
    b"(1700000000.001600) can0 123#112",
    b"(1700000000.001700) can0 123#11G2",
    b"(1700000000.001800) can0 123#112233445566778899",
    b"(1700000000.001810) can0 123#" + b"AB" * 12,
    b"(1700000000.0019) can0 123#11",
    b"(1700000000.1) can0 123#11",
    b"(1700000000.) can0 123#11",
    b"(.5) can0 123#11",
    b"(1.5) can0 123#11",
    b"(0.000001) can0 123#11",
    b"(99999999999.9999999) can0 123#11",
    b"(9007199254.740993) can0 123#11",
    b"(1234567890123.123456) can0 123#11",
    b"(1699999999.000000) can0 123#11",
    b"(1700000000.002000) can0 123#11 X",
    b"(1700000000.002100) can0 123#11 R extra",
    b"(1700000000.002200) can0",
    b"(1700000000.00",
    b"garbage \xff\xfe binary \x80",
    b"\x00\x01\x02",
    b"",
    b"   ",
    b"\r",
    b"(1700000000.002300)can0 123#11",
    b"1700000000.002400 can0 123#11",
    b"(1700000000.002500) can0 123456789#11",
    b"(1700000000.002600) can0 #11",
    b"(1700000000.002700) can0 123#11#22",
    b"(1700000000.002800) can0\t123#11",
    b"(1700000000.002810) ca\x0bn0 123#11",
    b"(1700000000.002900) a_very_long_interface_name_longer_than_32_bytes 123#11",
    b"(1700000000.002910) ifname_of_exactly_32_bytes_00000 123#11",
    b"(1700000000.003000) can0 12G#11",
    b"(1e9) can0 123#11",
    b"(inf) can0 123#11",
    b"(nan) can0 123#11",
    b"(1_000.5) can0 123#11",
    b"(+1.5) can0 123#11",
    b"(-1.5) can0 123#11",
    b"(1700000000.003200) CAN0 7FF#11",
    b"(1700000000.003300) can#0 123#11",
    b"(1700000000.003400) can0 123#11\r\r",
    b"(1700000000.003500) can0 123#11 R\r",
    b"(1700000000.003600) c 123#",
    b"(1700000000.003700) can2 18FEF1000#11",
] + [b"(1700000000.004%03d) can0 123#" % i + b"AB" * 39 + b" R" for i in range(12)]


def _dirty_text(lines: list[bytes], ending: bytes = b"\n") -> bytes:
    return ending.join(lines) + ending


def test_dirty_log_identical(monkeypatch) -> None:
    buf = _dirty_text(DIRTY)
    got = assert_same(buf, monkeypatch)
    assert got.bad and got.bad_blocks and got.skipped_records  # every kind of outcome
    assert got.width == 64  # the long CAN FD frame
    assert set(got.channels) >= {"can0", "can1", "vcan0", "CAN0"}
    assert_same(_dirty_text(DIRTY, b"\r\n"), monkeypatch)
    assert_same(_dirty_text(DIRTY)[:-1], monkeypatch)  # no newline after the last line
    assert_same(b"\n".join(DIRTY[::-1]), monkeypatch)
    for i in range(0, len(DIRTY), 3):  # every line on its own, first, and last
        assert_same(DIRTY[i], monkeypatch)
        assert_same(DIRTY[i] + b"\n" + DIRTY[0] + b"\n", monkeypatch)
        assert_same(DIRTY[0] + b"\n" + DIRTY[i], monkeypatch)


def test_group_whose_first_lines_are_bad(monkeypatch) -> None:
    """The numpy path takes its template from a group's first 4 lines: when they are all bad,
    the group's good lines go one by one, and 9+ bad lines become one bulk bad block."""
    good = [b"(1700000000.%06d) can0 123#1122334455667788" % i for i in range(10)]
    bad = [b"(1700000000.%06d) can0 123#11223344556677GG" % i for i in range(10)]
    assert_same(_dirty_text(bad[:5] + good + bad[5:]), monkeypatch)
    assert_same(_dirty_text(good[:1] + bad + good[1:]), monkeypatch)
    lengths = [b"(1700000000.%06d) can0 123#" % i + b"AB" * 39 for i in range(10)]
    assert_same(_dirty_text(lengths + good[:3] + lengths), monkeypatch)


def _random_lines(rng: np.random.Generator, n: int, corrupt: float, digits: int) -> bytes:
    """Lines of every plain shape (timestamp digits, interfaces, ID widths, lengths,
    suffixes, CRLF), a fraction of them with one byte changed or cut short. Timestamps have
    up to ``digits`` digits (more than 15 can be beyond 2**53: the C parser leaves those)."""
    names = [b"can0", b"can1", b"vcan12", b"c", b"x" * 32]
    out = []
    for _ in range(n):
        frac_digits = int(rng.integers(1, 8 if digits > 15 else 7))
        sec_digits = int(rng.integers(1, digits - frac_digits + 1))
        sec = int(rng.integers(0, 10**sec_digits))
        frac = int(rng.integers(0, 10**frac_digits))
        ext = bool(rng.integers(0, 2))
        can_id = int(rng.integers(0, 1 << 32 if ext else 1 << 12))
        idt = b"%08X" % can_id if ext else b"%03x" % can_id
        data = rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tobytes().hex()
        line = b"(%0*d.%0*d) %s %s#%s%s" % (
            sec_digits,
            sec,
            frac_digits,
            frac,
            names[int(rng.integers(0, len(names)))],
            idt,
            data.upper().encode() if rng.integers(0, 2) else data.encode(),
            [b"", b" R", b" T", b" r"][int(rng.integers(0, 4))],
        )
        if rng.random() < corrupt:
            pos = int(rng.integers(0, len(line)))
            if rng.integers(0, 2):
                line = line[:pos]
            else:
                line = line[:pos] + bytes([int(rng.integers(0, 256))]) + line[pos + 1 :]
        out.append(line + (b"\r\n" if rng.random() < 0.05 else b"\n"))
    return b"".join(out)


@pytest.mark.parametrize("seed", range(6))
def test_random_shapes_identical(monkeypatch, seed) -> None:
    rng = np.random.default_rng(seed)
    clean = seed % 2 == 1
    buf = _random_lines(rng, 3_000, corrupt=0.0 if clean else 0.03, digits=15 if clean else 18)
    got = cparse.parse(np.frombuffer(buf, np.uint8))
    assert (got.rejected == 0) == clean  # whole chunks by C, and mixed ones
    assert_same(buf, monkeypatch)
    for part in _chunks(buf, 7_000):
        assert_same(part, monkeypatch)


def _decode(log: Path, out: Path, env: dict) -> dict:
    js = out.with_suffix(".json")
    cmd = [sys.executable, "-m", "ecoshift.cli", "decode", str(log), "-o", f"{out}/"]
    cmd += ["-q", "--no-progress", "--summary-json", str(js)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    summary = json.loads(js.read_text())
    for key in ("elapsed_s", "frames_per_s", "outputs"):  # the run's time, its own out dir
        summary.pop(key)
    return summary


def test_decode_without_the_c_parser(tmp_path, project_layouts) -> None:
    """The CLI decodes the same with the C parser, with it switched off, and where no
    compiler exists (an empty cache and $CC naming no program): no error, same summary."""
    log = tmp_path / "m.log"
    synth.write_candump_mix(log, project_layouts, 20_000, seed=5, malformed_every=50)
    base = {**os.environ, "PYTHONPATH": str(ROOT), "ECOSHIFT_CACHE_DIR": str(tmp_path / "c1")}
    on = _decode(log, tmp_path / "on", base)
    off = _decode(log, tmp_path / "off", {**base, "ECOSHIFT_NO_C_PARSE": "1"})
    env = {**base, "ECOSHIFT_CACHE_DIR": str(tmp_path / "c2"), "CC": "no-such-compiler-xyz"}
    nocc = _decode(log, tmp_path / "nocc", env)
    assert not list((tmp_path / "c2").glob("candump-parse-*.so"))
    assert list((tmp_path / "c1").glob("candump-parse-*.so"))
    assert on == off == nocc
    assert on["bad_records"] == 400
    for name in ("EEC1.parquet", "ETC2.parquet"):
        assert (tmp_path / "on" / name).read_bytes() == (tmp_path / "off" / name).read_bytes()
        assert (tmp_path / "on" / name).read_bytes() == (tmp_path / "nocc" / name).read_bytes()
