"""Bad input is reported with its line or byte offset and counted; good frames still decode."""

from __future__ import annotations

import gzip
import struct

import can
import numpy as np
from logdecode_helpers import to_messages, write_log

from canlog import decode_file, decode_logs, synth
from canlog.pipeline import DecodeOptions

SMALL_CHUNKS = DecodeOptions(chunk_bytes=4096)


def _lines(path):
    return path.read_bytes().decode().splitlines(keepends=True)


def test_candump_corrupt_lines_have_line_numbers(tmp_path, project_db, frames_10k) -> None:
    path = tmp_path / "run.log"
    write_log(path, to_messages(frames_10k))
    lines = _lines(path)
    corrupt = {
        17: "(1700000000.5) can0 18FEF100#01020\n",  # odd number of hex digits
        2345: "(1700000000.6) can0 18FEF1#ZZ\n",  # bad ID/data
        2346: "\n",  # blank: skipped, not bad
        7000: lines[7000][:25] + "\n",  # truncated mid-line
        9999: "garbage without structure\n",
    }
    for idx, text in corrupt.items():
        lines[idx] = text
    path.write_text("".join(lines))
    _tables, summary = decode_file(path, project_db, SMALL_CHUNKS)
    bad_lines = sorted(b.line for b in summary.bad)
    assert bad_lines == [18, 2346, 7001, 10000]  # 1-based, across many 4 kB chunks
    assert summary.bad_count == 4
    assert summary.files[0].skipped_records == 1
    assert summary.frames == 10_000 - 5
    assert summary.decoded_frames == summary.frames
    assert all(b.text for b in summary.bad)
    assert "bad records: 4" in summary.render()


def test_asc_truncated_lines(tmp_path, project_db, frames_10k) -> None:
    path = tmp_path / "run.asc"
    write_log(path, to_messages(frames_10k)[:3000])
    lines = _lines(path)
    # header is 5 lines; frame lines follow
    lines[100] = lines[100][:30] + "\n"  # cut inside the data bytes
    lines[200] = lines[200].split()[0] + "\n"  # only a timestamp left
    path.write_text("".join(lines))
    _tables, summary = decode_file(path, project_db, SMALL_CHUNKS)
    assert sorted(b.line for b in summary.bad) == [101, 201]
    assert summary.frames == 3000 - 2
    assert summary.decoded_frames == summary.frames


def test_blf_corrupt_container_and_truncated_end(tmp_path, project_db, frames_10k) -> None:
    path = tmp_path / "run.blf"
    msgs = to_messages(frames_10k)[:4000]
    with can.BLFWriter(str(path), max_container_size=8192) as w:
        for m in msgs:
            w.on_message_received(m)
    data = bytearray(path.read_bytes())
    # locate the containers
    pos, containers = 144, []
    while pos < len(data):
        size = struct.unpack_from("<L", data, pos + 8)[0]
        containers.append((pos, size))
        pos += size + size % 4
    bad_at, _bad_size = containers[3]
    data[bad_at + 40 : bad_at + 60] = b"\x00" * 20  # inside the zlib stream
    cut = containers[-1][0] + 50  # the last container loses its end
    path.write_bytes(bytes(data[:cut]))
    tables, summary = decode_file(path, project_db)
    offsets = [b.offset for b in summary.bad]
    reasons = " | ".join(b.reason for b in summary.bad)
    assert bad_at in offsets and "zlib" in reasons
    assert containers[-1][0] in offsets and "truncated" in reasons
    # everything outside the broken containers decodes: ~8192/48 frames per container
    per = 8192 // 48
    assert 4000 - 4 * per <= summary.frames < 4000 - per
    assert summary.decoded_frames == summary.frames
    # the frames that did decode are the right ones, in order
    ref_ts = np.array([m.timestamp for m in msgs])
    got = np.sort(np.concatenate([t.timestamp_s for t in tables.values()]))
    assert np.isin(got, ref_ts).all()


def test_blf_garbage_between_objects(tmp_path, project_db, frames_10k) -> None:
    path = tmp_path / "run.blf"
    with can.BLFWriter(str(path), max_container_size=8192) as w:
        for m in to_messages(frames_10k)[:2000]:
            w.on_message_received(m)
    data = path.read_bytes()
    first_size = struct.unpack_from("<L", data, 144 + 8)[0]
    at = 144 + first_size + first_size % 4
    path.write_bytes(data[:at] + b"JUNKJUNKJUNK" + data[at:])
    _tables, summary = decode_file(path, project_db)
    assert [b.offset for b in summary.bad] == [at]
    assert "12 bytes skipped" in summary.bad[0].reason
    assert summary.frames == 2000


def test_truncated_gzip_is_reported(tmp_path, project_db, frames_10k) -> None:
    path = tmp_path / "run.log.gz"
    write_log(path, to_messages(frames_10k))
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    _tables, summary = decode_file(path, project_db, SMALL_CHUNKS)
    assert summary.bad_count >= 1
    assert any("ends early" in b.reason for b in summary.bad)
    assert 0 < summary.frames < 10_000


def test_csv_and_trc_bad_lines(tmp_path, project_db, frames_10k) -> None:
    for suffix, line_no, text in (
        (".csv", 51, "1.0,0x18fef100,1,0,0,8,!!notbase64\n"),
        (".trc", 60, "     41      3.000 DT  1 zzzz Rx -  8 01\n"),
    ):
        path = tmp_path / f"run{suffix}"
        write_log(path, to_messages(frames_10k)[:500])
        lines = _lines(path)
        lines.insert(line_no - 1, text)
        path.write_text("".join(lines))
        _tables, summary = decode_file(path, project_db)
        assert [b.line for b in summary.bad] == [line_no], suffix
        assert summary.frames == 500


def test_dbc_not_matching_the_log_shows_unknown_ids(tmp_path, project_db) -> None:
    import cantools

    other = cantools.database.load_string(
        'VERSION ""\nBU_: N\nBO_ 291 Foo: 8 N\n SG_ X : 0|8@1+ (1,0) [0|0] "" N\n',
        database_format="dbc",
    )
    layouts = __import__("controller.layout", fromlist=["x"]).compile_database(project_db)[0]
    batch = synth.random_frames(layouts, 5000, seed=3)
    path = tmp_path / "run.log"
    path.write_bytes(synth.candump_bytes(batch))
    summary = decode_logs([path], other)
    assert summary.match_mode == "id"
    assert summary.decoded_frames == 0
    assert summary.unknown_frames == 5000
    ids, counts = np.unique(batch.can_id, return_counts=True)
    assert {cid: n for (_ext, cid), n in summary.unknown.items()} == dict(
        zip(ids.tolist(), counts.tolist())
    )
    assert "no frame matched the DBC" in summary.render()


def test_wrong_length_frames_are_counted_not_decoded(tmp_path, project_db) -> None:
    text = (
        "(1.000000) can0 0CF00400#FF7D7DE01A00FFFF\n"
        "(1.010000) can0 0CF00400#FF7D7D\n"  # short: cantools raises
        "(1.020000) can0 0CF00400#FF7D7DE01A00FFFF\n"
    )
    path = tmp_path / "dlc.log"
    path.write_text(text)
    tables, summary = decode_file(path, project_db)
    eec1 = summary.messages["EEC1"]
    assert eec1.frames == 3 and eec1.decoded == 2 and dict(eec1.wrong_length) == {3: 1}
    assert len(tables["EEC1"]) == 2
    assert "EEC1: 1 frames not 8 bytes long were not decoded" in summary.render()


def test_gzip_plain_and_gz_decode_the_same(tmp_path, project_db, frames_10k) -> None:
    plain = tmp_path / "run.log"
    write_log(plain, to_messages(frames_10k))
    gz = tmp_path / "run.log.gz"
    with open(plain, "rb") as src, gzip.open(gz, "wb") as dst:
        dst.write(src.read())
    a, sa = decode_file(plain, project_db, SMALL_CHUNKS)
    b, sb = decode_file(gz, project_db)
    assert sa.frames == sb.frames == 10_000
    for name in a:
        assert (a[name].timestamp_s == b[name].timestamp_s).all()


def test_accept_long_frames_decodes_like_cantools_allow_excess(tmp_path, project_db) -> None:
    path = tmp_path / "long.log"
    # a 3-byte message of a plain DBC sent with 8 bytes
    import cantools

    db = cantools.database.load_string(
        'VERSION ""\nBU_: N\nBO_ 291 Short: 3 N\n SG_ W : 7|16@0+ (0.5,0) [0|0] "" N\n',
        database_format="dbc",
    )
    path.write_text("(1.0) can0 123#0102030405060708\n(1.1) can0 123#0A0B0C\n")
    tables, summary = decode_file(path, db)
    assert len(tables["Short"]) == 1 and dict(summary.messages["Short"].wrong_length) == {8: 1}
    tables, summary = decode_file(path, db, DecodeOptions(accept_long_frames=True))
    msg = db.get_message_by_name("Short")
    expected = [msg.decode(bytes.fromhex(h))["W"] for h in ("0102030405060708", "0A0B0C")]
    assert tables["Short"].values("W").tolist() == expected
    assert dict(summary.messages["Short"].wrong_length) == {8: 1}


def test_several_files_are_one_stream_with_their_own_line_numbers(tmp_path, project_db) -> None:
    a = tmp_path / "a.log"
    b = tmp_path / "b.log.gz"
    a.write_text("(1.0) can0 0CF00400#FF7D7DE01A00FFFF\nbad line\n")
    with gzip.open(b, "wt") as fh:
        fh.write("(2.0) can0 0CF00400#FF7D7DE01A00FFFF\n(2.1) can0 0CF00400#FF7D7DE01A00FFFF\nx\n")
    sink = __import__("canlog.pipeline", fromlist=["x"]).MemorySink()
    summary = decode_logs([a, b], project_db, [sink])
    assert [(b_.path.endswith("a.log"), b_.line) for b_ in summary.bad] == [(True, 2), (False, 3)]
    assert sink.tables()["EEC1"].timestamp_s.tolist() == [1.0, 2.0, 2.1]
    assert [f.frames for f in summary.files] == [1, 2]
