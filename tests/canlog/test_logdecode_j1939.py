"""J1939 semantics: null for not-available / error, named values are data, PGN matching."""

from __future__ import annotations

import cantools
import pytest

from canlog import decode_file
from canlog.pipeline import DecodeOptions


def _log(tmp_path, lines: list[str], name="run.log"):
    path = tmp_path / name
    path.write_text(
        "".join(f"({1700000000 + 0.01 * i:.6f}) can0 {ln}\n" for i, ln in enumerate(lines))
    )
    return path


def test_not_available_and_error_are_null(tmp_path, project_db) -> None:
    # EEC1 bytes 3-4 = EngSpeed (0.125 rpm/bit): FFFF n/a, FE00 error, FAFF max, FB00 specific
    path = _log(
        tmp_path,
        [
            "0CF00400#FFFFFFFFFFFFFFFF",
            "0CF00400#FFFFFF00FEFFFFFF",
            "0CF00400#FFFFFFFFFAFFFFFF",
            "0CF00400#FFFFFF00FBFFFFFF",
            "0CF00400#F07D7D401F00FFFF",
        ],
    )
    tables, summary = decode_file(path, project_db)
    eec1 = tables["EEC1"]
    assert eec1.valid("EngSpeed").tolist() == [False, False, True, False, True]
    assert eec1.values("EngSpeed")[2] == 8031.875
    assert eec1.values("EngSpeed")[4] == 0x1F40 * 0.125
    nulls = summary.messages["EEC1"].nulls["EngSpeed"]
    assert dict(nulls) == {"not_available": 1, "error": 1, "specific": 1}
    # DriversDemandEngPercentTorque (byte 2, offset -125): 0x7D -> 0 %
    assert eec1.values("DriversDemandEngPercentTorque")[4] == 0
    # EngTorqueMode 4 bits: 0x0 valid, 0xF "NotAvailable"
    assert eec1.valid("EngTorqueMode").tolist() == [False, False, False, False, True]


def test_named_values_above_the_range_are_data(tmp_path, project_db) -> None:
    # TC1 TransRequestedGear (byte 3): F9 Upshift1 and FD Hold are data; FE error, FF n/a
    path = _log(
        tmp_path,
        [
            "0C010327#FFFFF9FFFFFFFFFF",
            "0C010327#FFFFFDFFFFFFFFFF",
            "0C010327#FFFFFEFFFFFFFFFF",
            "0C010327#FFFFFFFFFFFFFFFF",
            "0C010327#FFFF7EFFFFFFFFFF",
        ],
    )
    tables, _ = decode_file(path, project_db)
    tc1 = tables["TC1"]
    assert tc1.valid("TransRequestedGear").tolist() == [True, True, False, False, True]
    assert tc1.values("TransRequestedGear")[:2].tolist() == [0xF9 - 125, 0xFD - 125]
    assert tc1.values("TransRequestedGear")[4] == 1


def test_pgn_matching_ignores_priority_and_source_address(tmp_path, project_db) -> None:
    lines = [
        "0CF00400#FF7D7DE01A00FFFF",  # EEC1 as in the DBC (SA 00)
        "18F00401#FF7D7DE01A00FFFF",  # EEC1 from engine #2 at priority 6
        "0C000F2A#FFFFFFFFFFFFFFFF",  # TSC1 from SA 2A to the retarder (DA 0F)
        "18FEE6EE#FFFFFFFFFFFFFFFF",  # a PGN not in the DBC
    ]
    path = _log(tmp_path, lines)
    tables, summary = decode_file(path, project_db)
    assert summary.match_mode == "pgn"
    assert tables["EEC1"].source_address.tolist() == [0x00, 0x01]
    assert tables["TSC1"].source_address.tolist() == [0x2A]
    assert tables["TSC1"].destination_address.tolist() == [0x0F]
    assert summary.unknown_frames == 1
    tables, summary = decode_file(path, project_db, DecodeOptions(match="pgn-sa"))
    assert len(tables["EEC1"]) == 1 and "TSC1" not in tables
    assert summary.unknown_frames == 3
    tables, summary = decode_file(path, project_db, DecodeOptions(match="id"))
    assert len(tables["EEC1"]) == 1
    assert summary.unknown_frames == 3


_SHARED = """VERSION ""
BU_: A B
BO_ 2364539904 EEC1_A: 8 A
 SG_ Speed : 24|16@1+ (0.125,0) [0|8031.875] "rpm" B
BO_ 2364539905 EEC1_B: 8 B
 SG_ Speed : 24|16@1+ (0.125,0) [0|8031.875] "rpm" A
BO_ 291 Plain: 2 A
 SG_ Word : 0|16@1+ (1,0) [0|65535] "" B
BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG";
BA_DEF_DEF_ "VFrameFormat" "J1939PG";
BA_ "VFrameFormat" BO_ 291 0;
"""


def test_shared_pgn_falls_back_to_source_address(tmp_path) -> None:
    db = cantools.database.load_string(_SHARED, database_format="dbc")
    path = _log(
        tmp_path,
        [
            "0CF00400#FFFFFF401FFFFFFF",
            "0CF00401#FFFFFF803EFFFFFF",
            "18F00402#FFFFFF803EFFFFFF",  # same PGN, a third SA: neither message
            "123#FFFF",  # a standard-ID message of the same DBC: exact match
        ],
    )
    tables, summary = decode_file(path, db)
    assert tables["EEC1_A"].values("Speed").tolist() == [1000.0]
    assert tables["EEC1_B"].values("Speed").tolist() == [2000.0]
    assert tables["Plain"].values("Word").tolist() == [0xFFFF]  # not J1939: no null rule
    assert summary.unknown_frames == 1
    assert any("several messages" in n for n in summary.notes)


_MUX = """VERSION ""
BU_: A
BO_ 100 Muxed: 8 A
 SG_ Sel M : 0|8@1+ (1,0) [0|0] "" A
 SG_ V0 m0 : 8|16@1+ (1,0) [0|0] "" A
 SG_ V1 m1 : 8|16@1+ (1,0) [0|0] "" A
BO_ 101 Floaty: 8 A
 SG_ F : 0|32@1+ (1,0) [0|0] "" A
BO_ 102 Fine: 8 A
 SG_ X : 0|8@1+ (1,0) [0|0] "" A
SIG_VALTYPE_ 101 F : 1;
"""


def test_multiplexed_and_float_messages_are_reported_not_crashing(tmp_path) -> None:
    db = cantools.database.load_string(_MUX, database_format="dbc")
    path = _log(
        tmp_path,
        [
            "064#0001020304050607",
            "065#0000803F00000000",
            "066#2A00000000000000",
            "064#0101020304050607",
        ],
    )
    tables, summary = decode_file(path, db)
    assert set(summary.skipped_messages) == {"Muxed", "Floaty"}
    assert "multiplexed" in summary.skipped_messages["Muxed"]
    assert "float" in summary.skipped_messages["Floaty"]
    assert dict(summary.unsupported) == {"Muxed": 2, "Floaty": 1}
    assert summary.unknown_frames == 0
    assert tables["Fine"].values("X").tolist() == [42]
    text = summary.render()
    assert "not supported" in text and "Muxed" in text


def test_unknown_message_filter_is_an_error(tmp_path, project_db) -> None:
    path = _log(tmp_path, ["0CF00400#FF7D7DE01A00FFFF"])
    with pytest.raises(ValueError, match="NoSuchMessage"):
        decode_file(path, project_db, DecodeOptions(messages=("NoSuchMessage",)))


def test_bam_transfers_are_reassembled_and_decoded(tmp_path, project_db) -> None:
    from controller import tp

    ec1 = project_db.get_message_by_name("EC1")
    values = {s.name: 0 for s in ec1.signals} | {"EngReferenceTorque": 2100}
    payload = ec1.encode(values, padding=True)
    frames = tp.bam_frames(0xFEE3, payload, 0x00, priority=6)
    broken = frames[:3] + frames[4:]  # packet 3 lost
    lines = [f"{cid:08X}#{d.hex().upper()}" for cid, d in frames + broken + frames]
    path = _log(tmp_path, lines)
    tables, summary = decode_file(path, project_db)
    assert tables["EC1"].values("EngReferenceTorque").tolist() == [2100, 2100]
    assert dict(summary.transport_completed) == {0xFEE3: 2}
    # the broken transfer is counted (reasons as controller.tp names them), never decoded
    assert summary.transport_aborted["out_of_sequence"] == 1
    assert "reassembled" in summary.render()


def test_channel_selection(tmp_path, project_db) -> None:
    path = tmp_path / "two.log"
    path.write_text(
        "(1.000000) can0 0CF00400#FF7D7DE01A00FFFF\n"
        "(1.001000) can1 0CF00400#FF7D7D401F00FFFF\n"
        "(1.002000) can1 0CF00400#FF7D7D401F00FFFF\n"
    )
    tables, summary = decode_file(path, project_db)
    assert len(tables["EEC1"]) == 3 and dict(summary.channels) == {"can0": 1, "can1": 2}
    assert "--channel selects one" in summary.render()
    tables, summary = decode_file(path, project_db, DecodeOptions(channel="can1"))
    assert tables["EEC1"].values("EngSpeed").tolist() == [1000.0, 1000.0]
    assert summary.frames == 2 and summary.other_channel_frames == 1


def test_pgn_keys_match_j1939_pgn_key_for_any_id() -> None:
    """The vectorised PGN key is ``controller.j1939.pgn_key`` for every kind of 29-bit ID."""
    import numpy as np

    from canlog.frames import FrameListBuilder
    from canlog.matching import UNKNOWN, Matcher
    from controller import j1939

    rng = np.random.default_rng(0)
    ids = rng.integers(0, 1 << 29, 20_000).tolist()
    ids += [0x0C000027, 0x0DEF0027, 0x0CF00400, 0x0DF00400, 0x18EAFF00, 0x19EA0000]

    class M:
        def __init__(self, i, fid):
            self.name, self.frame_id, self.is_extended, self.j1939 = f"M{i}", fid, True, True

    targets, seen = [], set()
    for fid in ids[::7] + ids[-6:]:
        if j1939.pgn_key(fid) not in seen:
            seen.add(j1939.pgn_key(fid))
            targets.append(M(len(targets), fid))
    matcher = Matcher(targets, "pgn")
    b = FrameListBuilder()
    for fid in ids:
        b.add(0.0, fid, True, b"\0" * 8)
    got = matcher.match(b.build())
    by_key = {j1939.pgn_key(t.frame_id): i for i, t in enumerate(targets)}
    expect = [by_key.get(j1939.pgn_key(fid), UNKNOWN) for fid in ids]
    assert got.tolist() == expect
