"""The shipped DBC: J1939 structure, attributes, and a round trip of every message."""

from __future__ import annotations

import math
import subprocess
import sys

import cantools
import pytest

from controller import j1939
from controller.layout import compile_database, default_dbc_path

DB = cantools.database.load_file(str(default_dbc_path()), strict=True)
LAYOUTS = {m.name: m for m in compile_database(DB)[0]}

PLANT_TO_CONTROLLER = [
    "EEC1",
    "EEC2",
    "EEC3",
    "EBC1",
    "CCVS1",
    "ETC1",
    "ETC2",
    "LFE1",
    "ACCS",
    "SSI",
]
CONTROLLER_TO_PLANT = ["TSC1", "TC1", "XBR", "EcoStatus", "EcoBhvTorque", "EcoBhvGear"]
STANDARD_PGNS = {
    "EEC1": 61444, "EEC2": 61443, "EEC3": 65247, "EBC1": 61441, "CCVS1": 65265, "ETC1": 61442,
    "ETC2": 61445, "LFE1": 65266, "ACCS": 61485, "SSI": 61459, "EC1": 65251, "TSC1": 0,
    "TC1": 256, "XBR": 1024, "TP_CM": 60416, "TP_DT": 60160,
}  # fmt: skip
ADDRESSES = {
    "Engine": 0x00,
    "Transmission": 0x03,
    "Brakes": 0x0B,
    "Cab": 0x17,
    "EcoController": 0x27,
}


def test_database_is_j1939():
    assert DB.dbc.attributes["ProtocolType"].value == "J1939"
    for msg in DB.messages:
        assert msg.protocol == "j1939", msg.name
        assert msg.is_extended_frame, msg.name
        assert msg.dbc.attributes["VFrameFormat"].value == 3, msg.name  # J1939PG
        assert msg.cycle_time and msg.cycle_time > 0, f"{msg.name} has no GenMsgCycleTime"
        assert msg.comment, f"{msg.name} is undocumented"


def test_required_messages_present_with_standard_pgns():
    names = {m.name for m in DB.messages}
    assert set(PLANT_TO_CONTROLLER + CONTROLLER_TO_PLANT) <= names
    for name, pgn in STANDARD_PGNS.items():
        assert j1939.pgn_of(DB.get_message_by_name(name).frame_id) == pgn, name
    for m in DB.messages:
        pgn = j1939.pgn_of(m.frame_id)
        if m.name not in STANDARD_PGNS:
            assert 0xFF00 <= pgn <= 0xFFFF, f"{m.name}: proprietary messages must be Proprietary B"


def test_ids_carry_real_addresses():
    for node in DB.nodes:
        assert node.dbc.attributes["NmStationAddress"].value == ADDRESSES[node.name]
    for m in DB.messages:
        (sender,) = m.senders
        assert j1939.source_address(m.frame_id) == ADDRESSES[sender], m.name
    assert j1939.destination_address(DB.get_message_by_name("TSC1").frame_id) == 0x00
    assert j1939.destination_address(DB.get_message_by_name("TC1").frame_id) == 0x03
    assert j1939.destination_address(DB.get_message_by_name("XBR").frame_id) == 0x0B


def test_standard_signals_have_spn_units_and_ranges():
    for m in DB.messages:
        if m.name not in STANDARD_PGNS or m.name.startswith("TP_"):
            continue
        for s in m.signals:
            assert s.spn, f"{m.name}.{s.name} has no SPN"
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}"
    assert DB.get_message_by_name("EEC1").get_signal_by_name("EngSpeed").unit == "rpm"
    assert (
        DB.get_message_by_name("CCVS1").get_signal_by_name("WheelBasedVehicleSpeed").unit == "km/h"
    )
    gear = DB.get_message_by_name("TC1").get_signal_by_name("TransRequestedGear")
    assert {
        0xF9: "Upshift1",
        0xF7: "Downshift1",
        0xFD: "HoldCurrentGear",
        0xFF: "TakeNoAction",
    }.items() <= {k: str(v) for k, v in gear.choices.items()}.items()


def _extreme_values(msg, which: str) -> dict:
    out = {}
    for s in msg.signals:
        out[s.name] = s.minimum if which == "min" else s.maximum
    return out


@pytest.mark.parametrize("name", sorted(LAYOUTS))
@pytest.mark.parametrize("which", ["min", "max"])
def test_round_trip_min_max(name, which):
    msg = DB.get_message_by_name(name)
    values = _extreme_values(msg, which)
    data = msg.encode(values, padding=True, strict=True)
    back = msg.decode(data, decode_choices=False)
    for s in msg.signals:
        assert math.isclose(back[s.name], values[s.name], rel_tol=0, abs_tol=s.scale / 2), s.name
        # every min/max of a J1939 data field is data, never an indicator
        raw = round((values[s.name] - s.offset) / s.scale)
        assert LAYOUTS[name].signal(s.name).status_of(raw) == j1939.Status.VALID, s.name


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_round_trip_not_available(name):
    """All-ones (J1939 "not available" / "take no action") in every field survives a round trip."""
    lay = LAYOUTS[name]
    msg = DB.get_message_by_name(name)
    data = b"\xff" * lay.length
    raw = msg.decode(data, decode_choices=False, scaling=False)
    assert msg.encode(raw, scaling=False, padding=True, strict=False) == data
    for s in lay.signals:
        if s.j1939:
            # all ones is "not available" unless the value table gives it a meaning
            # (e.g. TSC1 override mode 11b = speed/torque limit control)
            expected = s.choice_status.get(s.mask, j1939.Status.NOT_AVAILABLE)
            assert s.status_of(raw[s.name]) == expected, s.name


def test_cantools_dump_lists_messages_with_j1939_ids():
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(default_dbc_path())],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    for name in PLANT_TO_CONTROLLER + CONTROLLER_TO_PLANT:
        assert f"Name:           {name}\n" in out
        fid = DB.get_message_by_name(name).frame_id
        assert f"Id:             0x{fid:x}" in out
    assert "PGN:            0x0f004" in out and "Source:         0x00" in out  # EEC1


def test_docs_message_table_matches_dbc():
    from pathlib import Path

    from controller.dbc_info import markdown_table

    doc = (Path(__file__).parents[2] / "docs" / "can.md").read_text()
    assert markdown_table() in doc, "docs/can.md is out of date: run `ecoshift dbc --markdown`"
