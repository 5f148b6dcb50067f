"""J1939-21 BAM transport: EC1's 40 bytes over 8-byte frames."""

from __future__ import annotations

from controller.codec import Codec
from controller.tp import BamReassembler, bam_frames


def _ec1_payload():
    return Codec.load().encode("EC1", {"EngReferenceTorque": 1200, "EngSpeedAtIdlePoint1": 600})


def test_bam_round_trip_decodes_reference_torque():
    payload = _ec1_payload()
    frames = bam_frames(0xFEE3, payload, source_address=0x00)
    assert len(frames) == 1 + 6  # 40 bytes = 6 packets of 7
    assert frames[0][0] == 0x1CECFF00 and frames[1][0] == 0x1CEBFF00
    r = BamReassembler()
    out = [r.feed(i, d, 0.001 * k) for k, (i, d) in enumerate(frames)]
    assert out[:-1] == [None] * 6
    pgn, sa, data = out[-1]
    assert (pgn, sa, data) == (0xFEE3, 0x00, payload)
    codec = Codec.load()
    assert codec.decode(codec["EC1"].frame_id, data)["EngReferenceTorque"] == 1200


def test_bam_out_of_sequence_and_timeout_are_counted():
    frames = bam_frames(0xFEE3, _ec1_payload(), source_address=0x00)
    r = BamReassembler()
    r.feed(*frames[0], 0.0)
    r.feed(*frames[2], 0.01)  # packet 2 before packet 1
    assert r.stats.aborted["out_of_sequence"] == 1
    r.feed(*frames[0], 1.0)
    r.feed(*frames[1], 1.01)
    assert r.feed(*frames[2], 2.0) is None  # > T1 = 750 ms later
    assert r.stats.aborted["timeout"] == 1
    assert r.stats.aborted["unexpected_dt"] == 1
    assert not r.stats.completed
