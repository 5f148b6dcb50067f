"""Authenticated command frames, modelled on AUTOSAR SecOC: one EcoAuth frame per command group.

Why: any node on a J1939 bus can send TSC1 to the engine and TC1 to the gearbox; the 4-bit
checksums catch noise, not intent (and a corrupted frame passes them 1 time in 16). With a shared
key, the controller follows each group of commands (at most one TSC1, XBR and TC1, sent
back-to-back) with an EcoAuth frame:

- ``EcoAuthFreshness`` (24 bits): the low bits of a 64-bit freshness value FV = the sender's wall
  clock in 100 µs ticks, forced strictly increasing (time-based freshness: it survives a
  controller restart without shared state);
- ``EcoAuthCovers`` (3 bits): which of TSC1 (1), XBR (2), TC1 (4) the group holds;
- ``EcoAuthMAC`` (32 bits): AES-128-CMAC(key, data id | FV (8 bytes) | covers | the covered
  frames' data bytes in the order TSC1, XBR, TC1), truncated to its first 4 bytes.

The receiver (:class:`Verifier`, used by the plant as engine, gearbox and brakes) holds command
frames until their authenticator arrives and releases them only if: the MAC verifies over the
full FV it reconstructs from its own clock; FV is newer than the last accepted one (no replay);
FV is within ``window_s`` of its clock (no stale or held-back command); and every covered frame
is there with exactly those bytes. Everything else is refused and counted by reason; a refused
command is simply not applied, so the receiver behaves as with a lost controller (its command
timeout, then its own baseline). Threat model: docs/safety.md.

The key (16 bytes, 32 hex digits in a key file) is given to both nodes; it is never logged,
printed or written into a policy file.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

#: The command messages an authenticator can cover, in MAC order, with their Covers bit.
COVERED = ("TSC1", "XBR", "TC1")
COVER_BIT = {"TSC1": 1, "XBR": 2, "TC1": 4}
AUTH_MESSAGE = "EcoAuth"
DATA_ID = (0xFF13).to_bytes(3, "big")  # EcoAuth's PGN: binds the MAC to this use of the key
FV_TICK_S = 1e-4
FV_BITS = 24
MAC_BYTES = 4
DEFAULT_WINDOW_S = 1.0
KEY_BYTES = 16


class KeyFileError(ValueError):
    """The key file is missing or malformed; the text names the file (never the key)."""


def load_key(path: str | Path) -> bytes:
    """16 bytes from a file of 32 hex digits (whitespace and ``#`` comment lines ignored)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the key file: {exc.strerror}") from None
    digits = "".join(
        line.split("#", 1)[0].strip() for line in text.splitlines() if line.strip()
    ).replace(" ", "")
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise KeyFileError(f"{path}: the key must be {2 * KEY_BYTES} hex digits") from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(
            f"{path}: the key must be {2 * KEY_BYTES} hex digits (AES-128), found {len(digits)}"
        )
    return key


def write_key_file(path: str | Path) -> Path:
    """A new random key in ``path`` (mode 0600); refuses to overwrite an existing file."""
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write("# ecoshift command authentication key (AES-128); give it to both nodes\n")
        fh.write(os.urandom(KEY_BYTES).hex() + "\n")
    return path


class _Mac:
    """AES-CMAC with the key schedule done once (copying the context is ~3x faster)."""

    def __init__(self, key: bytes):
        if len(key) != KEY_BYTES:
            raise ValueError(f"the key must be {KEY_BYTES} bytes")
        self._base = cmac.CMAC(algorithms.AES(key))

    def tag(self, fv: int, covers: int, frames: Sequence[bytes]) -> bytes:
        c = self._base.copy()
        c.update(DATA_ID + fv.to_bytes(8, "big") + bytes((covers,)) + b"".join(frames))
        return c.finalize()[:MAC_BYTES]


def pack(fv: int, covers: int, mac: bytes) -> bytes:
    """The EcoAuth payload (layout in the DBC; little-endian fields)."""
    low = fv & ((1 << FV_BITS) - 1)
    return low.to_bytes(3, "little") + bytes((covers & 0x7,)) + mac


def unpack(data: bytes) -> tuple[int, int, bytes, int]:
    """(freshness low bits, covers, mac, reserved bits) of an EcoAuth payload."""
    return int.from_bytes(data[0:3], "little"), data[3] & 0x7, bytes(data[4:8]), data[3] >> 3


def fv_now(clock: Callable[[], float] = time.time) -> int:
    return int(clock() / FV_TICK_S)


class Authenticator:
    """The sender: command frames in, the same frames with an EcoAuth after each group out."""

    def __init__(self, key: bytes, ids: dict[str, int], clock: Callable[[], float] = time.time):
        self._mac = _Mac(key)
        self.clock = clock
        self.auth_id = ids[AUTH_MESSAGE]
        self._name_of = {ids[n]: n for n in COVERED}
        self.last_fv = 0
        self.groups = 0

    def next_fv(self) -> int:
        self.last_fv = max(self.last_fv + 1, fv_now(self.clock))
        return self.last_fv

    def authenticator(self, group: dict[str, bytes]) -> bytes:
        """The EcoAuth payload for one group {message name: data}."""
        covers = 0
        frames = []
        for name in COVERED:
            if name in group:
                covers |= COVER_BIT[name]
                frames.append(bytes(group[name]))
        fv = self.next_fv()
        self.groups += 1
        return pack(fv, covers, self._mac.tag(fv, covers, frames))

    def secure(self, frames: Iterable[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        """Insert an EcoAuth after each run of command frames (a repeated message starts a new
        group), so the receiver can verify each group as soon as it is complete."""
        out: list[tuple[int, bytes]] = []
        group: dict[str, bytes] = {}
        for can_id, data in frames:
            name = self._name_of.get(can_id)
            if name is None:
                if group:
                    out.append((self.auth_id, self.authenticator(group)))
                    group = {}
                out.append((can_id, data))
                continue
            if name in group:
                out.append((self.auth_id, self.authenticator(group)))
                group = {}
            group[name] = data
            out.append((can_id, data))
        if group:
            out.append((self.auth_id, self.authenticator(group)))
        return out


def authenticator_for(key_file: str | Path, codec) -> Authenticator:
    """The sender for a key file and the DBC's frame IDs (``codec``: controller.codec.Codec)."""
    ids = {n: codec[n].frame_id for n in (*COVERED, AUTH_MESSAGE)}
    return Authenticator(load_key(key_file), ids)


@dataclass
class VerifierStats:
    verified_groups: int = 0
    applied: Counter = field(default_factory=Counter)
    """Command frames released after verification, per message."""
    refused: Counter = field(default_factory=Counter)
    """Authenticators refused, by reason: bad_mac, replayed (FV not newer than the last
    accepted), stale (FV outside the window around our clock), missing_command (a covered frame
    not held), bad_format (reserved bits set, empty covers)."""
    unauthenticated: Counter = field(default_factory=Counter)
    """Command frames never released: replaced by a newer frame of the same message, or left
    when the authenticator covering them was refused."""

    def as_dict(self) -> dict:
        return {
            "verified_groups": self.verified_groups,
            "applied": dict(self.applied),
            "refused": dict(self.refused),
            "unauthenticated": dict(self.unauthenticated),
        }


class Verifier:
    """The receiver: holds command frames until an EcoAuth verifies them."""

    def __init__(
        self,
        key: bytes,
        clock: Callable[[], float] = time.time,
        window_s: float = DEFAULT_WINDOW_S,
    ):
        self._mac = _Mac(key)
        self.clock = clock
        self.window_ticks = int(window_s / FV_TICK_S)
        self.last_fv: int | None = None
        self._held: dict[str, tuple[bytes, object]] = {}
        self.stats = VerifierStats()

    def hold(self, name: str, data: bytes, payload: object) -> None:
        """A command frame arrived: keep it (and what it means) until its authenticator."""
        if name in self._held:
            self.stats.unauthenticated[name] += 1
        self._held[name] = (bytes(data), payload)

    def reconstruct(self, low: int, now_fv: int) -> int:
        """The full FV nearest to our clock whose low bits are ``low`` (handles the wrap)."""
        span = 1 << FV_BITS
        return now_fv + ((low - now_fv + span // 2) % span) - span // 2

    def verify(self, data: bytes) -> list[tuple[str, object]]:
        """An EcoAuth arrived: the (name, payload) of the commands it releases, or []."""
        low, covers, mac, reserved = unpack(data)
        names = [n for n in COVERED if covers & COVER_BIT[n]]
        reason = None
        if reserved or not names or len(data) != 8:
            reason = "bad_format"
        elif any(n not in self._held for n in names):
            reason = "missing_command"
        now = fv_now(self.clock)
        fv = self.reconstruct(low, now)
        if reason is None:
            frames = [self._held[n][0] for n in names]
            if self._mac.tag(fv, covers, frames) != mac:
                reason = "bad_mac"
            elif self.last_fv is not None and fv <= self.last_fv:
                reason = "replayed"
            elif abs(fv - now) > self.window_ticks:
                reason = "stale"
        if reason is not None:
            self.stats.refused[reason] += 1
            for n in names:
                if n in self._held:
                    self.stats.unauthenticated[n] += 1
                    del self._held[n]
            return []
        self.last_fv = fv
        self.stats.verified_groups += 1
        out = []
        for n in names:
            out.append((n, self._held.pop(n)[1]))
            self.stats.applied[n] += 1
        return out
