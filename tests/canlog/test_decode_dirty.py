"""Issue 12 item 2 and issue 17 item 9: dirty real logs are decoded, every odd record is
counted and reported, and the summary does not mislead.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from logdecode_helpers import write_log

from canlog import DecodeOptions, dbcload, decode_file
from canlog.summary import MIN_RATE_FRAMES
from controller import j1939, tp

DATA = Path(__file__).parent / "data"
NAMES_DBC = DATA / "na_names.dbc"
ROOT = Path(__file__).resolve().parents[2]

DM1_DBC = """VERSION ""
NS_ :
BS_:
BU_: ECU
BO_ 2566834942 DM1: 22 ECU
 SG_ MalfunctionLamp : 6|2@1+ (1,0) [0|3] "" Vector__XXX
 SG_ SPN1 : 16|19@1+ (1,0) [0|524287] "" Vector__XXX
 SG_ FMI1 : 35|5@1+ (1,0) [0|31] "" Vector__XXX
 SG_ OC1 : 40|7@1+ (1,0) [0|126] "" Vector__XXX
 SG_ SPN2 : 48|19@1+ (1,0) [0|524287] "" Vector__XXX
 SG_ FMI2 : 67|5@1+ (1,0) [0|31] "" Vector__XXX
 SG_ SPN5 : 144|19@1+ (1,0) [0|524287] "" Vector__XXX

BO_ 2364540158 EEC1: 8 ECU
 SG_ EngSpeed : 24|16@1+ (0.125,0) [0|8031.875] "rpm" Vector__XXX

BA_DEF_ BO_  "VFrameFormat" ENUM  "StandardCAN","ExtendedCAN","reserved","J1939PG";
BA_DEF_  "ProtocolType" STRING ;
BA_DEF_DEF_  "VFrameFormat" "J1939PG";
BA_DEF_DEF_  "ProtocolType" "J1939";
BA_ "ProtocolType" "J1939";
"""


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "decode", *map(str, args)],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        cwd=ROOT,
        timeout=120,
    )


def dm1_db(tmp_path):
    p = tmp_path / "dm1.dbc"
    p.write_text(DM1_DBC)
    return dbcload.load(p)[0]


def dtc(spn: int, fmi: int, oc: int) -> bytes:
    """4 bytes as the test DBC lays a DTC out: SPN 19 bits, FMI 5 bits, OC 7 bits."""
    return (spn | (fmi << 19) | (oc << 24)).to_bytes(4, "little")


def test_single_frame_and_bam_dm1_against_a_22_byte_dbc(tmp_path) -> None:
    db = dm1_db(tmp_path)
    single = bytes([0x40, 0xFF]) + dtc(110, 0, 3) + b"\xff\xff"  # one DTC: 8 bytes
    multi = bytes([0x40, 0xFF]) + dtc(110, 0, 3) + dtc(190, 2, 1)  # two DTCs: 10 bytes, BAM
    msgs = [
        can.Message(timestamp=1.0 + k, arbitration_id=0x18FECA00, data=single) for k in range(3)
    ]
    for k, (cid, data) in enumerate(tp.bam_frames(0xFECA, multi, 0x03)):
        msgs.append(can.Message(timestamp=10.0 + 0.05 * k, arbitration_id=cid, data=data))
    path = tmp_path / "dm1.log"
    write_log(path, msgs)
    tables, summary = decode_file(path, db)
    m = summary.messages["DM1"]
    assert m.decoded == 4 and m.padded == 4 and not m.wrong_length
    t = tables["DM1"]
    assert t.values("SPN1").tolist() == [110, 110, 110, 110]
    assert t.values("MalfunctionLamp").tolist() == [1, 1, 1, 1]
    assert t.valid("SPN2").tolist() == [False, False, False, True]  # FF FF FF: not available
    assert t.values("SPN2")[3] == 190 and t.values("FMI2")[3] == 2
    assert not t.valid("SPN5").any()  # beyond every frame: padded 0xFF
    assert summary.transport_completed == {0xFECA: 1}
    assert "(J1939 single-frame form)" in summary.render()


def test_dlc0_frames_and_lowercase_padded_ids_are_counted_like_python_can(tmp_path) -> None:
    db = dbcload.load(NAMES_DBC)[0]
    lines = [
        "(1700000000.000100) can0 18ff00fe#0000000000000000",  # lowercase 29-bit
        "(1700000000.000200) can0   18FF00FE#0000000000000000",  # space-padded
        "(1700000000.000300) can0 500#0000000000000000",
        "(1700000000.000400) can0 18FF00FE#",  # DLC 0
        "(1700000000.000500) can0 500#",  # DLC 0, 11-bit
        "(1700000000.000600)  can0  500#FFFFFFFFFFFFFFFF",
    ]
    path = tmp_path / "odd.log"
    path.write_text("\n".join(lines) + "\n")
    ref = list(can.LogReader(str(path)))
    tables, summary = decode_file(path, db)
    assert summary.frames == len(ref) == 6 and summary.bad_count == 0
    assert summary.messages["SWITCHES"].decoded == 2
    assert summary.messages["SWITCHES"].wrong_length == {0: 1}
    assert summary.messages["BODY11"].decoded == 2
    assert summary.messages["BODY11"].wrong_length == {0: 1}
    assert tables["BODY11"].values("DoorSwitch").tolist() == [0, 3]
    assert [r.is_extended_id for r in ref] == [True, True, False, True, False, False]


def test_11_and_29_bit_on_different_channels(tmp_path) -> None:
    db = dbcload.load(NAMES_DBC)[0]
    msgs = []
    for k in range(20):
        msgs.append(
            can.Message(timestamp=k * 0.1, arbitration_id=0x500, is_extended_id=False, channel=0)
        )
        msgs[-1].data = bytearray(8)
        msgs[-1].dlc = 8
        msgs.append(
            can.Message(
                timestamp=k * 0.1 + 0.01, arbitration_id=0x18FF00FE, data=bytes(8), channel=1
            )
        )
    path = tmp_path / "two.asc"
    write_log(path, msgs)
    _, summary = decode_file(path, db)
    assert summary.messages["BODY11"].decoded == 20 and summary.messages["SWITCHES"].decoded == 20
    assert sorted(summary.channels.values()) == [20, 20] and len(summary.channels) == 2
    _, one = decode_file(path, db, DecodeOptions(channel=sorted(summary.channels)[0]))
    assert one.frames == 20 and one.other_channel_frames == 20


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "numba"])
def test_bam_flood_from_hundreds_of_sources_matches_the_reference_reassembler(
    tmp_path, monkeypatch, compiled
) -> None:
    """254 senders start BAMs at once, interleaved; some sequences are broken or stop.

    Both ways the reassembly loop runs (plain Python for small chunks, numba-compiled for
    big ones) give what ``controller.tp.BamReassembler`` gives frame by frame."""
    from canlog import bam

    if compiled:
        monkeypatch.setattr(bam, "JIT_MIN_FRAMES", 0)
    else:
        monkeypatch.setattr(bam, "_jitted", None)
    rng = np.random.default_rng(3)
    streams = []
    for sa in range(254):
        payload = bytes(rng.integers(0, 256, int(rng.integers(9, 60)), dtype=np.uint8))
        frames = tp.bam_frames(0xFEE3 if sa % 2 else 0xFECA, payload, sa)
        if sa % 7 == 0:
            frames = frames[:1] + frames[2:]  # lost packet: out of sequence
        if sa % 11 == 0:
            frames = frames[:-1]  # stops: times out
        if sa % 13 == 0:
            frames = [*frames, frames[0]]  # restarts
        streams.append(frames)
    ordered = []
    t = 1000.0
    for k in range(max(len(s) for s in streams)):
        for s in streams:
            if k < len(s):
                ordered.append((t, *s[k]))
                t += 0.0002
    for k in range(30):  # DTs nobody announced
        ordered.append((t, j1939.frame_id(7, tp.PGN_TP_DT, 0xFE, 0xFF), bytes([k + 1]) + bytes(7)))
        t += 0.0002
    ref = tp.BamReassembler()
    done = sum(ref.feed(cid, data, ts) is not None for ts, cid, data in ordered)
    ref.expire(float("inf"))
    path = tmp_path / "flood.log"
    write_log(path, [can.Message(timestamp=ts, arbitration_id=c, data=d) for ts, c, d in ordered])
    _, summary = decode_file(path, dm1_db(tmp_path), DecodeOptions(chunk_bytes=1 << 14))
    assert sum(summary.transport_completed.values()) == done > 150
    assert summary.transport_completed == ref.stats.completed
    assert summary.transport_aborted == ref.stats.aborted
    assert {"out_of_sequence", "timeout", "restarted", "unexpected_dt"} <= set(ref.stats.aborted)
    dm1 = summary.messages["DM1"]  # 9..59-byte payloads against a 22-byte DM1
    assert dm1.decoded + sum(dm1.wrong_length.values()) == ref.stats.completed[0xFECA]
    assert dm1.padded > 0 and min(dm1.wrong_length) > 22


TRC = """;$FILEVERSION=2.1\r
;$STARTTIME=45244.92592592593\r
;$COLUMNS=N,O,T,B,I,d,R,L,D\r
;\r
      0         0.000 DT  1  CF004FE Rx -  8    00 00 00 00 00 00 00 00\r
      1         5.000 ER  1  -       Rx -  5    04 00 01 02 03\r
      2        10.000 DT  1  CF004FE Rx -  8    00 00 00 00 00 00 00 00\r
      3        12.000 ST  1  -       Rx -  4    00 00 00 08\r
      4        13.000 EC  1  -       Rx -  2    02 05\r
      5        14.000 ER  1  -       Rx -  5    04 00 01 02 03\r
      6        20.000 DT  1  CF004FE Rx -  8    00 00 00 00 00 00 00 00\r
"""


def test_trc_error_and_status_rows_are_counted(tmp_path) -> None:
    path = tmp_path / "peak.trc"
    path.write_bytes(TRC.encode())
    _, summary = decode_file(path, dm1_db(tmp_path))
    f = summary.files[0]
    assert summary.frames == 3 and summary.messages["EEC1"].decoded == 3
    assert f.other_kinds == {
        "TRC error frame rows (ER)": 2,
        "TRC status rows (ST)": 1,
        "TRC error counter rows (EC)": 1,
    }
    assert "TRC error frame rows (ER): 2" in summary.render()


def test_backwards_timestamps_keep_file_order_and_are_counted(tmp_path) -> None:
    ts = [10.0, 10.1, 10.2, 9.0, 9.1, 11.0, 10.5]
    path = tmp_path / "back.log"  # python-can's writer would clamp the steps
    path.write_text(
        "".join(f"({t:.6f}) can0 0CF00400#000000{k:02X}00000000\n" for k, t in enumerate(ts))
    )
    tables, summary = decode_file(path, dm1_db(tmp_path))
    assert tables["EEC1"].timestamp_s.tolist() == ts
    assert summary.files[0].backwards == 2 and summary.messages["EEC1"].backwards == 2
    assert "timestamps step backwards" in summary.render()


# --- issue 17 item 9 ---------------------------------------------------------------------


def test_rate_needs_enough_frames(tmp_path) -> None:
    msgs = [
        can.Message(timestamp=1 + 0.0004 * k, arbitration_id=0x0CF00400, data=bytes(8))
        for k in range(MIN_RATE_FRAMES - 1)
    ]
    path = tmp_path / "few.log"
    write_log(path, msgs)
    _, summary = decode_file(path, dm1_db(tmp_path))
    assert summary.messages["EEC1"].rate_hz is None
    row = next(ln for ln in summary.render().splitlines() if ln.startswith("EEC1"))
    assert row.split()[3] == "-"
    write_log(path, [*msgs, can.Message(timestamp=1.01, arbitration_id=0x0CF00400, data=bytes(8))])
    _, summary = decode_file(path, dm1_db(tmp_path))
    assert summary.messages["EEC1"].rate_hz is not None


def test_lockstep_log_is_detected_and_late_not_shown(tmp_path, project_db) -> None:
    """Every message once per 100 ms control period (the plant's lockstep bursts)."""
    names = ["ETC1", "EEC1", "EEC2", "CCVS1", "EBC1"]
    msgs = []
    for k in range(50):
        for i, n in enumerate(names):
            m = project_db.get_message_by_name(n)
            msgs.append(
                can.Message(
                    timestamp=1700000000 + 0.1 * k + 1e-5 * i,
                    arbitration_id=m.frame_id,
                    data=b"\xff" * m.length,
                )
            )
    path = tmp_path / "lockstep.log"
    write_log(path, msgs)
    _, summary = decode_file(path, project_db)
    assert summary.timing_real_time is False
    assert "not real time" in summary.timing_note
    text = summary.render()
    etc1 = next(ln for ln in text.splitlines() if ln.startswith("ETC1"))
    assert etc1.split()[5] == "-"  # late
    assert summary.messages["ETC1"].late == 49  # still in the JSON, flagged by timing_real_time


def test_real_time_log_is_not_flagged(tmp_path, project_layouts, project_db) -> None:
    from canlog import synth

    path = tmp_path / "rt.log"
    batch = synth.random_frames(project_layouts, 20000, seed=1)
    path.write_bytes(synth.candump_bytes(batch))
    _, summary = decode_file(path, project_db)
    assert summary.timing_real_time is True and not summary.timing_note


def test_garbage_is_escaped_and_counted_and_nothing_decoded_exits_1(tmp_path) -> None:
    path = tmp_path / "garbage.log"
    path.write_bytes(b"\x1b[2J\x00\xff\xfe binary\n" * 5 + b"(1.0) can0 123#0102030405\x1b[31m\n")
    js = tmp_path / "s.json"
    res = run_cli(path, "--summary-json", js)
    assert res.returncode == 1
    assert "\x1b" not in res.stdout and "\\x1b" in res.stdout
    assert "nothing decoded" in res.stderr and res.stderr.count("\n") == 1
    s = json.loads(js.read_text())
    assert s["bad_records"] == 6 and sum(s["bad_records_by_kind"].values()) == 6
    ok = run_cli(path, "--allow-empty", "-q")
    assert ok.returncode == 0


def test_many_malformed_records_are_all_counted_by_kind(tmp_path, project_layouts, project_db):
    from canlog import synth

    batch = synth.random_frames(project_layouts, 20000, seed=2)
    lines = synth.candump_bytes(batch).splitlines(keepends=True)
    bad_line = b"(1700000000.000001) can0 18FEF100#" + b"AB" * 39 + b" R\n"
    for i in range(0, len(lines), 20):
        lines[i] = bad_line
    path = tmp_path / "dirty.log"
    path.write_bytes(b"".join(lines))
    _, summary = decode_file(path, project_db, DecodeOptions(chunk_bytes=1 << 16))
    assert summary.bad_count == 1000 and summary.frames == 19000
    assert summary.bad_by_kind == {"N data bytes is not a CAN or CAN FD length": 1000}
    assert [b.line for b in summary.bad[:3]] == [1, 21, 41]
    assert summary.bad[-1].line == 1 + 20 * 199
