"""Authenticated commands (controller.secoc): what the verifier releases and what it refuses."""

from __future__ import annotations

import itertools
import os

import pytest

from controller.codec import Codec
from controller.secoc import (
    FV_BITS,
    FV_TICK_S,
    Authenticator,
    KeyFileError,
    Verifier,
    load_key,
    unpack,
    write_key_file,
)

CODEC = Codec.load()
IDS = {n: CODEC[n].frame_id for n in ("TSC1", "XBR", "TC1", "EcoAuth")}
NAME = {v: k for k, v in IDS.items()}
KEY = bytes(range(16))


class Clock:
    def __init__(self, t: float):
        self.t = t

    def __call__(self) -> float:
        return self.t


def _group(k: int) -> list[tuple[int, bytes]]:
    return [
        (IDS["TSC1"], bytes([k & 0xFF, 1, 2, 3, 4, 5, 6, 7])),
        (IDS["XBR"], bytes([8, k & 0xFF, 0, 0, 0, 0, 0, 1])),
        (IDS["TC1"], bytes([0xFD] + [0xFF] * 7)),
    ]


def _deliver(ver: Verifier, frames) -> list[str]:
    """Feed frames as the plant does; return the names of the commands released."""
    applied = []
    for can_id, data in frames:
        name = NAME[can_id]
        if name == "EcoAuth":
            applied += [n for n, _ in ver.verify(data)]
        else:
            ver.hold(name, data, payload=(name, data))
    return applied


def test_a_genuine_group_is_released_once_per_authenticator():
    clock = Clock(1_700_000_000.0)
    auth, ver = Authenticator(KEY, IDS, clock), Verifier(KEY, clock)
    for k in range(50):
        clock.t += 0.01
        frames = auth.secure(_group(k))
        assert [NAME[i] for i, _ in frames] == ["TSC1", "XBR", "TC1", "EcoAuth"]
        assert _deliver(ver, frames) == ["TSC1", "XBR", "TC1"]
    assert ver.stats.verified_groups == 50 and not ver.stats.refused


def test_repeated_message_starts_a_new_group_and_other_frames_close_one():
    auth = Authenticator(KEY, IDS, Clock(1e9))
    status = (0x18FF1027, bytes(8))
    tsc1 = _group(0)[0]
    out = auth.secure([tsc1, tsc1, _group(0)[1], status])
    assert [NAME.get(i, "EcoStatus") for i, _ in out] == [
        "TSC1", "EcoAuth", "TSC1", "XBR", "EcoAuth", "EcoStatus",
    ]  # fmt: skip


def test_rogue_commands_without_or_with_a_forged_authenticator_are_never_released():
    clock = Clock(1e9)
    ver = Verifier(KEY, clock)
    rogue = Authenticator(os.urandom(16), IDS, clock)  # valid frames, wrong key
    assert _deliver(ver, _group(1)) == []  # no authenticator at all: held, never applied
    assert _deliver(ver, rogue.secure(_group(2))) == []
    assert ver.stats.refused["bad_mac"] == 1
    assert ver.stats.unauthenticated["TSC1"] == 2  # the first held frame, then the refused one


@pytest.mark.parametrize("byte", [3, 4, 5, 6, 7, 0])
def test_a_bit_flipped_mac_freshness_or_command_is_refused(byte):
    clock = Clock(1e9)
    auth, ver = Authenticator(KEY, IDS, clock), Verifier(KEY, clock)
    frames = auth.secure(_group(0))
    can_id, data = frames[-1]
    if byte == 0:  # flip a bit of the command instead of the authenticator
        frames[0] = (frames[0][0], bytes([frames[0][1][0] ^ 0x10]) + frames[0][1][1:])
    else:
        data = bytearray(data)
        data[byte] ^= 0x04 if byte == 3 else 0x01  # byte 3: a reserved bit or a covers bit
        frames[-1] = (can_id, bytes(data))
    assert _deliver(ver, frames) == []
    assert sum(ver.stats.refused.values()) == 1


def test_replayed_and_stale_groups_are_refused():
    clock = Clock(1e9)
    auth, ver = Authenticator(KEY, IDS, clock), Verifier(KEY, clock)
    recorded = []
    for k in range(5):
        clock.t += 0.01
        recorded.append(auth.secure(_group(k)))
        assert len(_deliver(ver, recorded[-1])) == 3
    # replay inside the freshness window: FV not newer than the last accepted
    for frames in recorded:
        assert _deliver(ver, frames) == []
    assert ver.stats.refused["replayed"] == 5
    # a fresh verifier (plant restarted) has no history: the window still stops old captures
    later = Verifier(KEY, Clock(clock.t + 5.0))
    assert _deliver(later, recorded[-1]) == []
    assert later.stats.refused["stale"] == 1
    # and a group held back by a man in the middle for longer than the window
    held = auth.secure(_group(9))
    clock.t += 1.5
    assert _deliver(ver, held) == [] and ver.stats.refused["stale"] == 1


def test_mismatched_group_missing_command_and_reordering_are_refused():
    clock = Clock(1e9)
    auth, ver = Authenticator(KEY, IDS, clock), Verifier(KEY, clock)
    frames = auth.secure(_group(0))
    assert _deliver(ver, [frames[0], frames[3]]) == []  # XBR and TC1 never arrived
    assert ver.stats.refused["missing_command"] == 1
    clock.t += 0.01
    a, b = auth.secure(_group(1)), auth.secure(_group(2))
    mixed = [a[0], b[1], a[2], a[3]]  # XBR of another group: the bytes do not match
    assert _deliver(ver, mixed) == [] and ver.stats.refused["bad_mac"] == 1
    clock.t += 0.01
    c = auth.secure(_group(3))
    assert _deliver(ver, [c[3], *c[:3]]) == []  # authenticator before its commands


def test_freshness_low_bits_wrap_and_the_mac_covers_the_full_value():
    span_s = (1 << FV_BITS) * FV_TICK_S  # the 24-bit low part wraps every ~28 min
    t_wrap = 1000 * span_s
    clock = Clock(t_wrap - 0.05)
    auth, ver = Authenticator(KEY, IDS, clock), Verifier(KEY, clock)
    lows = []
    for k in range(10):
        clock.t += 0.01  # crosses the wrap at k = 4
        frames = auth.secure(_group(k))
        lows.append(unpack(frames[-1][1])[0])
        assert _deliver(ver, frames) == ["TSC1", "XBR", "TC1"], k
    assert max(lows) > (1 << FV_BITS) - 1000 and min(lows) < 1000  # the low bits did wrap
    # the same low bits one wrap later are another freshness value: the MAC does not match
    old = auth.secure(_group(20))
    clock.t += span_s
    ver2 = Verifier(KEY, clock)
    assert _deliver(ver2, old) == [] and ver2.stats.refused["bad_mac"] == 1


def test_sender_freshness_is_strictly_increasing_even_when_the_clock_stalls_or_steps_back():
    clock = Clock(1e9)
    auth = Authenticator(KEY, IDS, clock)
    fvs = [auth.next_fv() for _ in range(5)]
    clock.t -= 10
    fvs += [auth.next_fv() for _ in range(5)]
    assert all(b > a for a, b in itertools.pairwise(fvs))


def test_key_files(tmp_path):
    path = write_key_file(tmp_path / "k")
    assert (path.stat().st_mode & 0o077) == 0
    assert len(load_key(path)) == 16
    with pytest.raises(FileExistsError):
        write_key_file(path)  # never overwrites a key someone made
    bad = tmp_path / "bad"
    bad.write_text("abcd\n")
    with pytest.raises(KeyFileError, match=r"bad: the key must be 32 hex digits"):
        load_key(bad)
    with pytest.raises(KeyFileError, match="cannot read"):
        load_key(tmp_path / "missing")
    bad.write_text("zz" * 16)
    with pytest.raises(KeyFileError) as exc:
        load_key(bad)
    assert "zz" not in str(exc.value)  # the message never echoes key material
