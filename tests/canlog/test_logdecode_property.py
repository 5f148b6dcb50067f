"""Property: the vectorised decoder equals cantools on random DBC layouts, frame by frame.

Random DBCs (both byte orders, signed and unsigned, 1..64-bit fields, integer and float
scales and offsets, value tables, 1..8 and 9..64-byte messages) are loaded by cantools and
compiled by ``controller.layout``; random payloads are decoded by both. Every value the
decoder calls data must equal ``Message.decode(data, decode_choices=False)`` exactly, with the
same int/float kind; every value it calls null must be a non-VALID raw value under
``SignalLayout.status_of`` (only possible in J1939 messages).
"""

from __future__ import annotations

import random

import cantools
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from logdecode_dbcgen import dbc_text, random_message_signals

from canlog.vdecode import MessageDecoder
from controller import j1939, layout


def _check(db, rng: np.random.Generator, n: int) -> int:
    layouts, skipped = layout.compile_database(db, skip_unsupported=True)
    assert not skipped
    checked = 0
    for lay in layouts:
        msg = db.get_message_by_name(lay.name)
        dec = MessageDecoder(lay)
        data = rng.integers(0, 256, (n, lay.length), dtype=np.uint8)
        data[0] = 0xFF  # all "not available"
        data[1] = 0x00
        if n > 2:
            data[2] = 0x80
        cols, _status = dec.decode(dec.rows(data, np.arange(n)))
        for i in range(n):
            payload = data[i].tobytes()
            ref = msg.decode(payload, decode_choices=False)
            raw = msg.decode(payload, decode_choices=False, scaling=False)
            for s in lay.signals:
                values, valid = cols[s.name]
                is_valid = True if valid is None else bool(valid[i])
                unsigned_raw = raw[s.name] & s.mask
                assert is_valid == (s.status_of(unsigned_raw) == j1939.Status.VALID), (
                    lay.name,
                    s.name,
                    raw[s.name],
                )
                if is_valid:
                    got = values[i].item() if hasattr(values[i], "item") else values[i]
                    assert got == ref[s.name], (lay.name, s.name, raw[s.name], got, ref[s.name])
                    assert isinstance(got, int) == isinstance(ref[s.name], int), (
                        s.name,
                        type(got),
                        type(ref[s.name]),
                    )
                    checked += 1
    return checked


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), is_j1939=st.booleans())
def test_random_layouts_match_cantools(seed: int, is_j1939: bool) -> None:
    rnd = random.Random(seed)
    messages = []
    for k in range(rnd.randint(1, 3)):
        length = rnd.choice([1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 12, 16, 40, 64])
        ext = is_j1939 or rnd.random() < 0.5
        fid = (0x18FF0000 | (k << 8) | 0x27) if ext else 0x100 + k
        messages.append((f"M{k}", fid, ext, length, random_message_signals(rnd, length)))
    db = cantools.database.load_string(dbc_text(messages, is_j1939), database_format="dbc")
    assert all((m.protocol == "j1939") == is_j1939 for m in db.messages)
    assert _check(db, np.random.default_rng(seed), 40) > 0 or all(
        not m.signals for m in db.messages
    )


def test_big_endian_and_signed_edges() -> None:
    """Hand-picked layouts that break naive decoders: BE across bytes, 64-bit, sign bits."""
    from logdecode_dbcgen import GenSignal

    sigs = [
        GenSignal("BeCross", 7, 12, False, True, 0.5, -3, {}),  # Motorola MSB at bit 7, 12 bits
        GenSignal("Le44", 20, 44, True, False, 0.001, 0, {}),
    ]
    wide = [GenSignal("Le56", 8, 56, True, False, 1, 0, {})]  # identity -> int beyond 2**53
    full = [GenSignal("Signed64", 0, 64, True, True, 1, 0, {})]
    unaligned = [GenSignal("U63", 1, 63, True, False, 2, 0.5, {})]  # 9-byte window path
    db = cantools.database.load_string(
        dbc_text(
            [
                ("A", 0x10, False, 8, sigs),
                ("B", 0x11, False, 8, full),
                ("C", 0x12, False, 16, unaligned),
                ("D", 0x13, False, 8, wide),
            ],
            False,
        ),
        database_format="dbc",
    )
    assert _check(db, np.random.default_rng(1), 300) > 1000
