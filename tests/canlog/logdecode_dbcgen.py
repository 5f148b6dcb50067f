"""Random DBC text for property tests: non-overlapping signals of both byte orders."""

from __future__ import annotations

import random
from dataclasses import dataclass

SCALES = [1, 2, 3, 10, 1.0, 0.5, 0.125, 0.1, 0.001, 0.05, 3.90625e-3, 1.7e-5, 123.456, -0.25, 7]
OFFSETS = [0, 0, -125, 40, 0.5, -0.1, 1000, -40.0, 2.5e-3, -15.687, 32768]
CHOICE_NAMES = ["NotAvailable", "Error", "Upshift1", "Reserved", "TakeNoAction", "Park", "On"]


@dataclass
class GenSignal:
    name: str
    start: int
    length: int
    little_endian: bool
    signed: bool
    scale: float
    offset: float
    choices: dict[int, str]


def _bits_le(start: int, length: int) -> set[int]:
    return set(range(start, start + length))


def _bits_be(msb_linear: int, length: int) -> set[int]:
    out = set()
    for k in range(length):
        p = msb_linear + k  # MSB-first linear position
        out.add((p // 8) * 8 + 7 - p % 8)
    return out


def random_message_signals(rng: random.Random, length_bytes: int, max_signals: int = 8):
    nbits = 8 * length_bytes
    used: set[int] = set()
    signals = []
    for j in range(rng.randint(1, max_signals)):
        for _attempt in range(20):
            length = rng.choice(
                [1, 2, 3, 4, 5, 7, 8, 8, 10, 12, 16, 16, 20, 24, 31, 32, 33, 48, 57, 63, 64]
            )
            if length > nbits:
                continue
            little = rng.random() < 0.6
            if little:
                start = rng.randint(0, nbits - length)
                bits = _bits_le(start, length)
                dbc_start = start
            else:
                msb = rng.randint(0, nbits - length)
                bits = _bits_be(msb, length)
                dbc_start = (msb // 8) * 8 + (7 - msb % 8)
            if bits & used:
                continue
            used |= bits
            signed = rng.random() < 0.35 and length > 1
            choices = {}
            if rng.random() < 0.3:
                top = (1 << length) - 1
                for v in {top, max(top - 1, 0), min(top, 249), 0}:
                    choices[v] = rng.choice(CHOICE_NAMES)
            signals.append(
                GenSignal(
                    f"S{j}",
                    dbc_start,
                    length,
                    little,
                    signed,
                    rng.choice(SCALES),
                    rng.choice(OFFSETS),
                    choices if not signed else {},
                )
            )
            break
    return signals


def dbc_text(messages: list[tuple[str, int, bool, int, list[GenSignal]]], j1939: bool) -> str:
    """messages: (name, frame_id, extended, length, signals)."""
    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", "", "BU_: Node", ""]
    vals = []
    for name, fid, ext, length, sigs in messages:
        dbc_id = fid | (0x80000000 if ext else 0)
        lines.append(f"BO_ {dbc_id} {name}: {length} Node")
        for s in sigs:
            order = 1 if s.little_endian else 0
            sign = "-" if s.signed else "+"
            lines.append(
                f" SG_ {s.name} : {s.start}|{s.length}@{order}{sign} ({s.scale!r},{s.offset!r}) "
                f'[0|0] "u" Node'
            )
            if s.choices:
                items = " ".join(f'{v} "{n}"' for v, n in sorted(s.choices.items(), reverse=True))
                vals.append(f"VAL_ {dbc_id} {s.name} {items} ;")
        lines.append("")
    lines.append(
        'BA_DEF_ BO_  "VFrameFormat" ENUM  "StandardCAN","ExtendedCAN","reserved","J1939PG";'
    )
    lines.append('BA_DEF_DEF_  "VFrameFormat" "%s";' % ("J1939PG" if j1939 else "StandardCAN"))
    lines.extend(vals)
    return "\n".join(lines) + "\n"
