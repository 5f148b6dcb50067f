"""Issue 12: the DBCs and logs real users have.

* DBCs CANdb++ accepts load (unused VAL_ / SIG_VALTYPE_, VECTOR__INDEPENDENT_SIG_MSG, DLC-0
  pseudo-messages, J1939 messages all at SA 0xFE), with one warning line; --strict-dbc refuses.
* Not-available by the value table's name, whatever the spelling; all-ones data stays data.
* Values equal cantools' on every frame it decodes, in every log format, on a DBC with 11-bit
  and 29-bit messages (the J1939 rules only for the 29-bit J1939 ones).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest
from logdecode_helpers import to_messages, write_log

from canlog import DecodeOptions, dbcload, decode_file, synth
from controller import j1939, layout

DATA = Path(__file__).parent / "data"
VECTOR_DBC = DATA / "vector_j1939.dbc"
NAMES_DBC = DATA / "na_names.dbc"
ROOT = Path(__file__).resolve().parents[2]


def run_cli(*args, cwd=None) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    return subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "decode", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd or ROOT,
        timeout=120,
    )


# --- DBC loading -------------------------------------------------------------------------


def test_plain_cantools_refuses_or_skips_what_candb_accepts() -> None:
    """The file really is the problem case: cantools >= 45.1 raises on it."""
    version = tuple(int(x) for x in cantools.__version__.split(".")[:2])
    if version >= (45, 1):
        with pytest.raises(Exception, match="unused VAL_"):
            cantools.database.load_file(str(VECTOR_DBC), strict=False)
    else:  # older cantools loads it, with the DLC-0 pseudo-message as a message
        db = cantools.database.load_file(str(VECTOR_DBC), strict=False)
        assert "PseudoNoBytes" in [m.name for m in db.messages]


def test_vector_dbc_loads_and_reports_what_was_ignored() -> None:
    db, report = dbcload.load(VECTOR_DBC)
    assert [m.name for m in db.messages] == ["EEC1", "CCVS1", "TriggerFrame"]
    assert sorted(report.unused_val) == [
        "VAL_ 2147487744 Ghost",
        "VAL_ 2566844926 RemovedSignal",
        "VAL_ 3221225472 OrphanLevel",
        "VAL_ 3221225472 OrphanSwitch",
    ]
    assert sorted(report.unused_valtype) == [
        "SIG_VALTYPE_ 2566844926 RemovedFloat",
        "SIG_VALTYPE_ 3221225472 OrphanFloat",
    ]
    assert [p.split()[0] for p in report.pseudo_messages] == [
        "PseudoNoBytes",
        "VECTOR__INDEPENDENT_SIG_MSG",
    ]
    # the value tables of real signals survive, texts with ';' included
    eec1 = db.get_message_by_name("EEC1")
    assert str(eec1.get_signal_by_name("EngTorqueMode").choices[0]) == "LowIdleGovernor; no request"
    assert str(db.get_message_by_name("CCVS1").signals[0].choices[3]) == "Unavailable"
    with pytest.raises(dbcload.DbcLoadError, match=r"--strict-dbc.*4 VAL_ entries"):
        dbcload.load(VECTOR_DBC, strict=True)


def test_clean_text_keeps_a_clean_dbc_byte_identical() -> None:
    text = layout.default_dbc_path().read_text(encoding="cp1252")
    cleaned, report = dbcload.clean_text(text)
    assert cleaned == text and not report


def _sa00_log(tmp_path: Path, dbc) -> Path:
    """EEC1 and CCVS1 from SA 0x00 and 0x17 (the DBC says SA 0xFE), plus the DLC-0 trigger."""
    db, _ = dbcload.load(dbc)
    eec1, ccvs1 = db.get_message_by_name("EEC1"), db.get_message_by_name("CCVS1")
    msgs = []
    for k in range(40):
        t = 1700000000.0 + k * 0.02
        sa = 0x00 if k % 2 else 0x17
        data = eec1.encode({"EngTorqueMode": k % 16, "EngSpeed": 800 + k}, strict=False)
        msgs.append(can.Message(timestamp=t, arbitration_id=0x0CF00400 | sa, data=data))
        if k % 5 == 0:
            data = ccvs1.encode({"ParkingBrakeSwitch": 3, "WheelBasedVehicleSpeed": 50.0})
            msgs.append(can.Message(timestamp=t + 0.001, arbitration_id=0x18FEF100 | sa, data=data))
    msgs.append(can.Message(timestamp=1700000001.0, arbitration_id=0, is_extended_id=False))
    path = tmp_path / "truck.log"
    write_log(path, msgs)
    return path


def test_cli_decodes_with_a_vector_dbc_and_one_warning_line(tmp_path) -> None:
    log = _sa00_log(tmp_path, VECTOR_DBC)
    js = tmp_path / "s.json"
    res = run_cli(log, "--dbc", VECTOR_DBC, "--summary-json", js)
    assert res.returncode == 0, res.stderr
    warnings = [ln for ln in res.stderr.splitlines() if ln]
    assert len(warnings) == 1 and "warning" in warnings[0]
    assert "4 VAL_ entries" in warnings[0] and "VECTOR__INDEPENDENT_SIG_MSG" in warnings[0]
    s = json.loads(js.read_text())
    assert s["decoded_frames"] == 40 + 8 + 1 and s["unknown_frames"] == 0
    assert len(s["dbc_ignored"]["unused_val"]) == 4
    eec1 = next(m for m in s["messages"] if m["name"] == "EEC1")
    assert eec1["source_addresses"] == {"0x00": 20, "0x17": 20}  # SA 0xFE DBC, PGN match
    ccvs1 = next(m for m in s["messages"] if m["name"] == "CCVS1")
    assert ccvs1["nulls"] == {"ParkingBrakeSwitch": {"not_available": 8}}  # "Unavailable"
    strict = run_cli(log, "--dbc", VECTOR_DBC, "--strict-dbc")
    assert strict.returncode == 2
    assert strict.stderr.count("\n") == 1 and "refused with --strict-dbc" in strict.stderr


# --- not available by the value table's name ----------------------------------------------

SPELLINGS = {
    "SwUnavailable": (3, "not_available"),
    "SwNotSupported": (3, "not_available"),
    "SwNotAvailOrNotSupp": (3, "not_available"),
    "SwNotAvailNotInstalled": (3, "not_available"),
    "SwDontCare": (3, "not_available"),
    "SwSaeReserved": (1, "reserved"),  # named reserved inside the generic data range
    "SwErrorIndicator": (1, "error"),
    "SwNotAvailableSpaced": (3, "not_available"),
}


@pytest.mark.parametrize(
    "name,status",
    [
        ("Unavailable", j1939.Status.NOT_AVAILABLE),
        ("NotSupported", j1939.Status.NOT_AVAILABLE),
        ("NotAvailableOrNotSupported", j1939.Status.NOT_AVAILABLE),
        ("NotAvailableNotInstalled", j1939.Status.NOT_AVAILABLE),
        ("DontCare_TakeNoAction", j1939.Status.NOT_AVAILABLE),
        ("Take no action", j1939.Status.NOT_AVAILABLE),
        ("SNA", j1939.Status.NOT_AVAILABLE),
        ("SAEReserved", j1939.Status.RESERVED),
        ("Reserved_for_SAE", j1939.Status.RESERVED),
        ("NotDefined", j1939.Status.RESERVED),
        ("Error", j1939.Status.ERROR),
        ("Error_Indicator", j1939.Status.ERROR),
        ("HeaterOff", j1939.Status.VALID),
        ("NoError", j1939.Status.VALID),
        ("ErrorActive", j1939.Status.VALID),
        ("Upshift1", j1939.Status.VALID),
        ("HoldCurrentGear", j1939.Status.VALID),
        ("NotInLowIdle", j1939.Status.VALID),
    ],
)
def test_value_name_rule(name, status) -> None:
    assert j1939.classify_choice(name) == status


def test_every_spelling_is_null_and_all_ones_data_stays_data(tmp_path) -> None:
    db, _ = dbcload.load(NAMES_DBC)
    sw = db.get_message_by_name("SWITCHES")
    body = db.get_message_by_name("BODY11")
    n = 30
    values = {s: v for s, (v, _) in SPELLINGS.items()}
    values.update(HeaterControl=3, CanState=1, Level=50)
    msgs = []
    for k in range(n):
        t = 100.0 + 0.1 * k
        msgs.append(can.Message(timestamp=t, arbitration_id=sw.frame_id, data=sw.encode(values)))
        data = body.encode({"DoorSwitch": 3, "Level": 102})  # 11-bit: all ones is data
        msgs.append(
            can.Message(timestamp=t + 0.01, arbitration_id=0x500, is_extended_id=False, data=data)
        )
    path = tmp_path / "names.log"
    write_log(path, msgs)
    tables, summary = decode_file(path, db)
    t = tables["SWITCHES"]
    for sig, (_, status) in SPELLINGS.items():
        assert not t.valid(sig).any(), sig
        assert summary.messages["SWITCHES"].nulls[sig] == {status: n}, sig
    assert t.valid("HeaterControl").all() and (t.values("HeaterControl") == 3).all()
    assert t.valid("CanState").all() and (t.values("CanState") == 1).all()  # "ErrorActive"
    b = tables["BODY11"]
    assert b.valid("DoorSwitch").all() and (b.values("DoorSwitch") == 3).all()
    assert b.valid("Level").all() and (b.values("Level") == 255 * 0.4).all()  # raw 0xFF


# --- equality with cantools in every format ------------------------------------------------

FORMATS = (".log", ".asc", ".blf", ".trc", ".csv")


@pytest.fixture(scope="module")
def mixed_frames():
    db, _ = dbcload.load(NAMES_DBC)
    layouts, _ = layout.compile_database(db)
    batch = synth.random_frames(layouts, 3000, seed=5, invalid_fraction=0.3)
    return db, batch


@pytest.mark.parametrize("suffix", FORMATS)
def test_equal_to_cantools_in_every_format(tmp_path, mixed_frames, suffix) -> None:
    db, batch = mixed_frames
    path = tmp_path / f"mixed{suffix}"
    write_log(path, to_messages(batch, channel=0))
    reference = list(can.LogReader(str(path)))
    assert len(reference) == len(batch)
    tables, summary = decode_file(path, db, DecodeOptions(workers=1))
    assert summary.decoded_frames == len(reference) and summary.bad_count == 0
    layouts = {m.name: m for m in layout.compile_database(db)[0]}
    cursor = dict.fromkeys(tables, 0)
    checked = nulls = 0
    for ref in reference:
        msg = db.get_message_by_frame_id(ref.arbitration_id)
        row = cursor[msg.name]
        cursor[msg.name] += 1
        tab = tables[msg.name]
        assert tab.timestamp_s[row] == ref.timestamp
        want = msg.decode(bytes(ref.data), decode_choices=False)
        raw = msg.decode(bytes(ref.data), decode_choices=False, scaling=False)
        for sig in layouts[msg.name].signals:
            values, valid = tab.columns[sig.name]
            is_j1939 = ref.is_extended_id and msg.protocol == "j1939"
            if valid is not None and not valid[row]:
                assert is_j1939 and sig.status_of(raw[sig.name]) != j1939.Status.VALID
                nulls += 1
                continue
            assert not is_j1939 or sig.status_of(raw[sig.name]) == j1939.Status.VALID
            got = values[row].item()
            assert got == want[sig.name] and type(got) is type(want[sig.name])
            checked += 1
    assert all(cursor[k] == len(tables[k]) for k in tables)
    assert checked > 10_000 and nulls > 500
    # the 11-bit message's all-ones values were seen, and were data
    assert (tables["BODY11"].values("DoorSwitch") == 3).any()


def test_compiled_dbc_cache_is_keyed_by_content(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("ECOSHIFT_CACHE_DIR", str(tmp_path / "cache"))
    dbc = tmp_path / "v.dbc"
    dbc.write_bytes(VECTOR_DBC.read_bytes())
    first = dbcload.compile_file(dbc)
    assert len(list((tmp_path / "cache").glob("dbc-*.pkl"))) == 1
    again = dbcload.compile_file(dbc)  # from the cache
    assert again.layouts == first.layouts and again.report.unused_val == first.report.unused_val
    assert [m.name for m in again.layouts] == ["EEC1", "CCVS1", "TriggerFrame"]
    # an edited DBC is compiled afresh, never served stale
    dbc.write_text(dbc.read_text().replace("(0.125,0)", "(0.25,0)"))
    edited = dbcload.compile_file(dbc)
    assert edited.layouts[0].signal("EngSpeed").scale == 0.25
    assert len(list((tmp_path / "cache").glob("dbc-*.pkl"))) == 2
    # strict is part of the key: the tolerant entry never satisfies --strict-dbc
    with pytest.raises(dbcload.DbcLoadError):
        dbcload.compile_file(dbc, strict=True)
    # an unusable cache directory is ignored
    monkeypatch.setenv("ECOSHIFT_CACHE_DIR", str(dbc))  # a file, not a directory
    assert dbcload.compile_file(dbc).layouts == edited.layouts
