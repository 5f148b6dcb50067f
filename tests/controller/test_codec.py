"""The hot-path codec against cantools, and its J1939 rules (status, length, matching)."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import j1939
from controller.codec import Codec, CodecError
from controller.layout import default_dbc_path

DB = cantools.database.load_file(str(default_dbc_path()))
CODEC = Codec.load()
NAMES = sorted(CODEC.messages)
Status = j1939.Status


def _pack(lay, raws: list[int]) -> bytes:
    v = lay.unused_ones
    for s, r in zip(lay.signals, raws):
        assert s.little_endian
        v |= (r & s.mask) << s.shift
    return v.to_bytes(lay.length, "little")


def _dbc_raw_range(s) -> tuple[int, int]:
    lo = max(0, math.ceil((s.minimum - s.offset) / s.scale - 1e-9))
    hi = min(s.max_valid_raw, math.floor((s.maximum - s.offset) / s.scale + 1e-9))
    return lo, hi


@st.composite
def frames(draw, valid_only: bool, in_dbc_range: bool = False):
    name = draw(st.sampled_from(NAMES))
    lay = CODEC[name].layout
    raws = []
    for s in lay.signals:
        lo, top = (0, s.max_valid_raw if valid_only else s.mask)
        if in_dbc_range:
            lo, top = _dbc_raw_range(s)
        raws.append(draw(st.integers(lo, top)))
    return name, raws


def _cantools_decode(name, data):
    return DB.get_message_by_name(name).decode(data, decode_choices=False, allow_truncated=False)


@settings(max_examples=400, deadline=None)
@given(frames(valid_only=True))
def test_valid_raw_values_equal_cantools(frame):
    name, raws = frame
    cm = CODEC[name]
    data = _pack(cm.layout, raws)
    ours = cm.decode(data)
    ref = _cantools_decode(name, data)
    for s, v in zip(cm.layout.signals, ours):
        assert v is not None, f"{name}.{s.name} raw valid but decoded None"
        assert v == ref[s.name], f"{name}.{s.name}: {v!r} != cantools {ref[s.name]!r}"
        assert type(v) is type(ref[s.name]) or isinstance(v, float) == isinstance(
            ref[s.name], float
        )


@settings(max_examples=400, deadline=None)
@given(frames(valid_only=False))
def test_any_raw_value_is_a_number_equal_to_cantools_or_none_with_status(frame):
    name, raws = frame
    cm = CODEC[name]
    data = _pack(cm.layout, raws)
    ours = cm.decode(data)
    ref = _cantools_decode(name, data)
    assert cm.decode_raw(data) == tuple(raws)
    for s, r, v in zip(cm.layout.signals, raws, ours):
        status = s.status_of(r)
        if v is None:
            assert status != Status.VALID, f"{name}.{s.name}: None with VALID status"
        else:
            assert status == Status.VALID and v == ref[s.name], f"{name}.{s.name} raw {r}"


@settings(max_examples=300, deadline=None)
@given(frames(valid_only=True, in_dbc_range=True))
def test_encode_decode_round_trip(frame):
    name, raws = frame
    cm = CODEC[name]
    data = _pack(cm.layout, raws)
    values = cm.decode(data)
    assert cm.encode_values(values) == data


def test_not_available_is_none_not_8191():
    data = bytes.fromhex("ff7d7dffffffffff")
    d = CODEC.decode(0x0CF00400, data)
    assert d["EngSpeed"] is None and d.status_of("EngSpeed") == Status.NOT_AVAILABLE
    assert DB.decode_message(0x0CF00400, data)["EngSpeed"] == 8191.875  # what cantools says
    assert d["DriversDemandEngPercentTorque"] == 0
    err = bytes.fromhex("ff7d7d00feffffff")
    assert CODEC.decode(0x0CF00400, err).status_of("EngSpeed") == Status.ERROR


def test_named_parameter_specific_values_are_data():
    tc1 = CODEC.decode(
        CODEC["TC1"].frame_id, CODEC.encode("TC1", {"TransRequestedGear": "Upshift1"})
    )
    assert tc1.raw[tc1.message.index["TransRequestedGear"]] == 0xF9
    assert tc1.status_of("TransRequestedGear") == Status.VALID
    assert tc1.status_of("TransGearShiftInhibitRequest") == Status.NOT_AVAILABLE  # take no action
    lfe = CODEC["LFE1"]
    inf_economy = lfe.encode_values([10.0, None, None, None, None])
    raw = bytearray(inf_economy)
    raw[2:4] = (0xFB00).to_bytes(2, "little")
    d = CODEC.decode(lfe.frame_id, bytes(raw))
    assert d["EngInstantaneousFuelEconomy"] is None
    assert d.status_of("EngInstantaneousFuelEconomy") == Status.SPECIFIC


def test_wrong_length_rejected_and_counted():
    c = Codec.load()
    for n in range(0, 9):
        if n != 8:
            assert c.decode(0x0CF00400, bytes(n)) is None
            assert c.last_reject == "bad_length"
    assert c.decode(0x0CF00400, bytes(12)) is None  # CAN FD length
    assert c.stats.bad_length["EEC1"] == 9
    assert c.decode(0x0CF00400, bytes(8)) is not None


def test_unknown_ids_ignored_and_counted():
    c = Codec.load()
    assert c.decode(0x18FECA00, bytes(8)) is None  # DM1: not in our DBC
    assert c.decode(0x18FECA00, bytes(8)) is None
    assert c.decode(0x123, bytes(8), is_extended=False) is None
    assert c.stats.unknown_ids[0x18FECA00] == 2 and c.stats.unknown_ids[0x123] == 1


def test_matching_by_pgn_and_source_address_ignores_priority():
    c = Codec.load()
    eec1 = c.encode("EEC1", {"EngSpeed": 800.0})
    assert c.decode(0x18F00400, eec1)["EngSpeed"] == 800.0  # priority 6 instead of 3
    assert c.decode(0x0CF00401, eec1) is None  # engine #2 (SA 0x01) is not our engine
    loose = Codec.load(match="pgn")
    assert loose.decode(0x0CF004EE, eec1)["EngSpeed"] == 800.0  # any source address
    tsc1 = loose.encode("TSC1", {"EngOverrideCtrlMode": 0}, counter=0)
    # TSC1 to another destination still matches by PGN, but its checksum covers the ID
    assert loose.decode(0x0C0001EE, tsc1) is None and loose.last_reject == "bad_checksum"


def test_fold_examples_from_the_reference_note():
    assert j1939.fold_da2018(0x6BA) == 3
    assert j1939.fold_nibble(0x6BA) == 5


@pytest.mark.parametrize("fold", ["da2018", "nibble"])
def test_tsc1_counter_and_checksum(fold):
    c = Codec.load(folds={"TSC1": fold})
    for counter in range(8):
        data = c.encode(
            "TSC1", {"EngOverrideCtrlMode": 2, "EngRqedTorque_TorqueLimit": 33}, counter=counter
        )
        raw = c["TSC1"].decode_raw(data)
        idx = c["TSC1"].index
        total = j1939.checksum_sum(c["TSC1"].frame_id, data, counter)
        assert raw[idx["TSC1MessageChecksum"]] == j1939.FOLDS[fold](total)
        assert c.decode(0x0C000027, data)["TSC1MessageCounter"] == counter
        for byte in range(8):
            for bit in range(8):
                bad = bytearray(data)
                bad[byte] ^= 1 << bit
                d = c.decode(0x0C000027, bytes(bad))
                if d is not None:  # only possible when the flip keeps sum and checksum consistent
                    assert (
                        j1939.FOLDS[fold](
                            j1939.checksum_sum(0x0C000027, bad, d.raw[idx["TSC1MessageCounter"]])
                        )
                        == d.raw[idx["TSC1MessageChecksum"]]
                    )
    assert c.stats.bad_checksum["TSC1"] + c.stats.bad_counter["TSC1"] > 400


def test_tsc1_with_counter_and_checksum_not_available_is_honoured():
    c = Codec.load()
    data = bytearray(c.encode("TSC1", {"EngOverrideCtrlMode": 0}, counter=0))
    data[7] = 0xFF
    assert c.decode(0x0C000027, bytes(data)) is not None
    xbr = bytearray(c.encode("XBR", {"ExternalAccelerationDemand": -1.0}, counter=3))
    xbr[7] = 0xFF  # XBR counter/checksum are mandatory: 15/15 is just a bad checksum
    assert c.decode(0x0C040B27, bytes(xbr)) is None


def test_plant_and_controller_share_one_fold():
    sender, receiver = Codec.load(folds={"TSC1": "nibble"}), Codec.load(folds={"TSC1": "nibble"})
    data = sender.encode(
        "TSC1", {"EngOverrideCtrlMode": 2, "EngRqedTorque_TorqueLimit": 12}, counter=5
    )
    assert receiver.decode(0x0C000027, data) is not None
    mismatched = Codec.load(folds={"TSC1": "da2018"})
    rejected = sum(
        mismatched.decode(
            0x0C000027, sender.encode("TSC1", {"EngRqedTorque_TorqueLimit": t}, counter=1)
        )
        is None
        for t in range(-20, 20)
    )
    assert rejected >= 20  # a receiver with the other fold rejects most frames


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e9, -200.0])
def test_encode_refuses_nan_inf_and_out_of_range_naming_the_signal(bad):
    with pytest.raises(CodecError, match=r"TSC1\.EngRqedTorque_TorqueLimit"):
        CODEC.encode(
            "TSC1", {"EngOverrideCtrlMode": 2, "EngRqedTorque_TorqueLimit": bad}, counter=0
        )


def test_encode_errors_name_message_and_signal():
    with pytest.raises(CodecError, match="unknown signal"):
        CODEC.encode("EEC1", {"EngineSpeed": 1.0})
    with pytest.raises(CodecError, match="no message 'EEC9'"):
        CODEC.encode("EEC9", {})
    with pytest.raises(CodecError, match="no value named 'Sideways'"):
        CODEC.encode("TC1", {"TransRequestedGear": "Sideways"})
    with pytest.raises(CodecError, match="counter is required"):
        CODEC.encode("TSC1", {"EngOverrideCtrlMode": 2})


def test_unused_bits_are_sent_as_ones():
    data = CODEC.encode("EcoSwitches", {"EcoAssistEnableSwitch": 1})
    assert data == bytes([0xFD]) + b"\xff" * 7
