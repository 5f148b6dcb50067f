"""A seeded fault plan for the fault-injecting relay (``ecoshift faultbus``): what to do per frame.

Pure logic, no I/O: :class:`FaultInjector` takes one frame (and the relay's clock) and returns
what leaves the relay and when, so the same plan and seed give the same faults on every run and
the decisions are testable without a bus. The relay (``plant_sim.faultbus``) does the I/O.

Fault kinds (each limited to chosen IDs and a direction, ``a2b``, ``b2a`` or ``both``):

- ``drop``       drop the frame with probability ``p``;
- ``delay``      hold it ``delay_ms`` + uniform[0, ``jitter_ms``) (probability ``p``);
- ``duplicate``  send it twice (probability ``p``);
- ``reorder``    hold it until up to ``window`` later frames of its direction have passed
  (at most ``hold_ms``), so it arrives after them (probability ``p``);
- ``bitflip``    flip ``bits`` random payload bits (probability ``p``);
- ``truncate``   cut the payload to a random shorter length, DLC included (probability ``p``);
- ``outage``     drop everything matching during bursts of ``duration_ms`` every ``every_ms``
  (first at ``start_ms``; ``every_ms`` 0 = one burst);
- ``babble``     a babbling idiot: during the same kind of bursts, inject ``rate_hz`` frames/s
  with ID ``babble_id`` (default 0x00000000, the highest priority) and random payloads.

Time is seconds on the relay's clock since its first frame, so burst onsets are the same
distance into the drive whatever the start-up took. Every injected fault is returned as a
:class:`FaultEvent` for the log, and counted.
"""

from __future__ import annotations

import json
import random
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path

KINDS = ("drop", "delay", "duplicate", "reorder", "bitflip", "truncate", "outage", "babble")
DIRECTIONS = ("a2b", "b2a", "both")
#: J1939 frames match by PGN + source address, ignoring the 3 priority bits (docs/can.md).
MATCH_MASK = 0x03FFFFFF


class FaultPlanError(ValueError):
    """The fault plan is malformed; the text names the fault and the field."""


@dataclass(frozen=True)
class Frame:
    """The parts of a CAN frame the relay forwards (python-can independent)."""

    can_id: int
    data: bytes
    is_extended_id: bool = True
    is_fd: bool = False


@dataclass(frozen=True)
class Fault:
    """One fault of the plan. Fields a kind does not use are ignored."""

    kind: str
    p: float = 1.0
    """Probability per matching frame (drop, delay, duplicate, reorder, bitflip, truncate)."""
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    window: int = 3
    """reorder: the held frame is released after 1..window later frames of its direction."""
    hold_ms: float = 50.0
    """reorder: longest hold when traffic stops (lockstep waits for the held frame)."""
    bits: int = 1
    duration_ms: float = 0.0
    every_ms: float = 0.0
    start_ms: float = 0.0
    rate_hz: float = 2000.0
    babble_id: int = 0x00000000
    ids: frozenset[int] | None = None
    """Frame IDs this fault applies to (priority bits ignored); None = every frame."""
    direction: str = "both"

    def __post_init__(self) -> None:
        where = f"fault {self.kind!r}"
        if self.kind not in KINDS:
            raise FaultPlanError(f"unknown fault kind {self.kind!r} (one of {', '.join(KINDS)})")
        if self.direction not in DIRECTIONS:
            raise FaultPlanError(f"{where}: direction {self.direction!r} not in {DIRECTIONS}")
        if not 0.0 <= self.p <= 1.0:
            raise FaultPlanError(f"{where}: p={self.p} outside [0, 1]")
        for name in ("delay_ms", "jitter_ms", "hold_ms", "duration_ms", "every_ms", "start_ms"):
            if getattr(self, name) < 0:
                raise FaultPlanError(f"{where}: {name}={getattr(self, name)} is negative")
        if self.window < 1 or self.bits < 1:
            raise FaultPlanError(f"{where}: window and bits must be >= 1")
        if self.kind in ("outage", "babble") and self.duration_ms <= 0:
            raise FaultPlanError(f"{where}: needs duration_ms > 0")
        if self.every_ms and self.every_ms < self.duration_ms:
            raise FaultPlanError(f"{where}: every_ms={self.every_ms} < duration_ms")
        if self.kind == "babble" and self.rate_hz <= 0:
            raise FaultPlanError(f"{where}: rate_hz must be > 0")

    def applies(self, direction: str, can_id: int) -> bool:
        if self.direction != "both" and self.direction != direction:
            return False
        return self.ids is None or (can_id & MATCH_MASK) in self.ids

    def burst_at(self, t_s: float) -> tuple[int, float] | None:
        """(burst index, burst start s) if ``t_s`` is inside a burst of outage/babble."""
        t_ms = t_s * 1e3 - self.start_ms
        if t_ms < 0:
            return None
        k = int(t_ms // self.every_ms) if self.every_ms else 0
        if t_ms - k * (self.every_ms or 0.0) < self.duration_ms:
            return k, (self.start_ms + k * (self.every_ms or 0.0)) / 1e3
        return None

    def onsets(self, until_s: float) -> list[float]:
        """Burst onsets (s) up to ``until_s`` (outage/babble), for hand-back latencies."""
        if self.kind not in ("outage", "babble"):
            return []
        out, t = [], self.start_ms / 1e3
        while t <= until_s:
            out.append(t)
            if not self.every_ms:
                break
            t += self.every_ms / 1e3
        return out


@dataclass(frozen=True)
class FaultPlan:
    seed: int = 0
    faults: tuple[Fault, ...] = ()

    def describe(self) -> str:
        if not self.faults:
            return "no faults (plain relay)"
        return "; ".join(_describe(f) for f in self.faults)


def _describe(f: Fault) -> str:
    defaults = {x.name: x.default for x in fields(Fault)}
    used = _USED[f.kind]
    parts = [f"{k}={getattr(f, k)}" for k in used if k == "p" or getattr(f, k) != defaults[k]]
    ids = "all" if f.ids is None else "+".join(f"0x{i:08X}" for i in sorted(f.ids))
    return f"{f.kind}({', '.join(parts)}; ids={ids}; dir={f.direction})"


_USED = {
    "drop": ("p",),
    "delay": ("p", "delay_ms", "jitter_ms"),
    "duplicate": ("p",),
    "reorder": ("p", "window", "hold_ms"),
    "bitflip": ("p", "bits"),
    "truncate": ("p",),
    "outage": ("duration_ms", "every_ms", "start_ms"),
    "babble": ("duration_ms", "every_ms", "start_ms", "rate_hz", "babble_id"),
}


def _resolve_id(token: str, names: dict[str, int] | None, where: str) -> int:
    token = token.strip()
    if names and token in names:
        return names[token] & MATCH_MASK
    try:
        return int(token, 0) & MATCH_MASK
    except ValueError:
        known = ", ".join(sorted(names)) if names else "none loaded"
        raise FaultPlanError(
            f"{where}: id {token!r} is neither a message name ({known}) nor a number"
        ) from None


def fault_from_dict(d: dict, names: dict[str, int] | None = None, where: str = "fault") -> Fault:
    """A :class:`Fault` from a plan entry; ``ids`` may be message names (``names``) or numbers."""
    d = dict(d)
    known = {f.name for f in fields(Fault)} | {"dir"}
    bad = set(d) - known
    if bad:
        raise FaultPlanError(f"{where}: unknown field(s) {', '.join(sorted(bad))}")
    if "dir" in d:
        d["direction"] = d.pop("dir")
    if "kind" not in d:
        raise FaultPlanError(f"{where}: no 'kind'")
    ids = d.pop("ids", None)
    if isinstance(ids, str):
        ids = [x for x in ids.replace("+", ",").split(",") if x]
    if ids is not None:
        d["ids"] = frozenset(_resolve_id(str(x), names, where) for x in ids)
    if isinstance(d.get("babble_id"), str) and names and d["babble_id"] in names:
        d["babble_id"] = names[d["babble_id"]]  # a message name: its full ID, priority included
    conv = {f.name: f.type for f in fields(Fault)}
    try:
        for k, v in list(d.items()):
            if conv.get(k) in ("float",) and not isinstance(v, float):
                d[k] = float(v)
            elif conv.get(k) == "int" and not isinstance(v, int):
                d[k] = int(v, 0) if isinstance(v, str) else int(v)
    except (TypeError, ValueError) as exc:
        raise FaultPlanError(f"{where}: {exc}") from None
    try:
        return Fault(**d)
    except TypeError as exc:
        raise FaultPlanError(f"{where}: {exc}") from None


def parse_fault_spec(spec: str, names: dict[str, int] | None = None) -> Fault:
    """``KIND[:key=value,...]``, ids joined with ``+``: ``drop:p=0.05,ids=TSC1+TC1,dir=b2a``."""
    kind, _, rest = spec.partition(":")
    d: dict = {"kind": kind.strip()}
    for part in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, value = part.partition("=")
        if not eq:
            raise FaultPlanError(f"fault {spec!r}: {part!r} is not key=value")
        d[key.strip()] = value.strip()
    return fault_from_dict(d, names, where=f"fault {spec!r}")


def load_plan(path: str | Path, names: dict[str, int] | None = None) -> FaultPlan:
    """A JSON plan: ``{"seed": 1, "faults": [{"kind": "drop", "p": 0.01, "ids": ["TSC1"]}]}``."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FaultPlanError(f"{path}: not JSON: {exc}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("faults", []), list):
        raise FaultPlanError(f"{path}: expected an object with a 'faults' list")
    faults = tuple(
        fault_from_dict(f, names, where=f"{path}: faults[{i}]")
        for i, f in enumerate(raw.get("faults", []))
    )
    return FaultPlan(seed=int(raw.get("seed", 0)), faults=faults)


@dataclass
class FaultEvent:
    """One injected fault, as logged."""

    t_s: float
    direction: str
    kind: str
    can_id: int
    detail: str = ""


@dataclass
class DirectionStats:
    received: int = 0
    sent: int = 0
    send_failed: int = 0
    """Frames the destination bus refused (hub gone); counted, not retried."""
    pending: int = 0
    """Held for reordering."""
    queued: int = 0
    """Delayed, not yet due (the relay keeps this up to date)."""
    faults: Counter = field(default_factory=Counter)

    def balance(self) -> int:
        """received - dropped + duplicated + injected - sent - failed - held - queued.

        0 when every frame is accounted for: the relay loses nothing it does not count.
        """
        f = self.faults
        return (
            self.received
            - f["drop"]
            - f["outage"]
            + f["duplicate"]
            + f["babble"]
            - self.sent
            - self.send_failed
            - self.pending
            - self.queued
        )


@dataclass
class Release:
    """A frame leaving the relay at ``t_s`` (relay clock)."""

    t_s: float
    frame: Frame


class FaultInjector:
    """The plan for one direction: frames in, (release time, frame) out, events logged."""

    def __init__(self, plan: FaultPlan, direction: str):
        self.direction = direction
        self.faults = [f for f in plan.faults if f.direction in ("both", direction)]
        # one stream per direction: a2b and b2a draw independent, reproducible numbers
        self.rng = random.Random(f"{plan.seed}:{direction}")
        self.events: list[FaultEvent] = []
        self.stats = DirectionStats()
        self._held: list[list] = []  # reorder: [frames_left, deadline_s, frame]
        self._babble_sent: dict[tuple[int, int], int] = {}

    def _event(self, t: float, kind: str, can_id: int, detail: str = "") -> None:
        self.events.append(FaultEvent(t, self.direction, kind, can_id, detail))
        self.stats.faults[kind] += 1

    def on_frame(self, frame: Frame, t_s: float) -> list[Release]:
        """What leaves the relay for one received frame (already counted as received)."""
        self.stats.received += 1
        out: list[Release] = []
        # frames held for reordering are released once enough later frames passed
        for h in self._held:
            h[0] -= 1
        out += self._release_held(t_s, lambda h: h[0] <= 0)
        delay = 0.0
        copies = 1
        held = False
        for f in self.faults:
            if not f.applies(self.direction, frame.can_id):
                continue
            k = f.kind
            if k == "outage":
                if f.burst_at(t_s) is not None:
                    self._event(t_s, "outage", frame.can_id)
                    return out
                continue
            if k == "babble" or self.rng.random() >= f.p:
                continue
            if k == "drop":
                self._event(t_s, "drop", frame.can_id)
                return out
            if k == "delay":
                d = (f.delay_ms + self.rng.random() * f.jitter_ms) / 1e3
                delay += d
                self._event(t_s, "delay", frame.can_id, f"{d * 1e3:.2f} ms")
            elif k == "duplicate":
                copies += 1
                self._event(t_s, "duplicate", frame.can_id)
            elif k == "reorder" and not held:
                n = self.rng.randint(1, f.window)
                self._held.append([n, t_s + f.hold_ms / 1e3, frame])
                held = True
                self._event(t_s, "reorder", frame.can_id, f"after {n} frames")
            elif k == "bitflip" and frame.data:
                data = bytearray(frame.data)
                flipped = self.rng.sample(range(8 * len(data)), min(f.bits, 8 * len(data)))
                for b in flipped:
                    data[b // 8] ^= 1 << (b % 8)
                frame = Frame(frame.can_id, bytes(data), frame.is_extended_id, frame.is_fd)
                self._event(t_s, "bitflip", frame.can_id, "bits " + "+".join(map(str, flipped)))
            elif k == "truncate" and frame.data:
                n = self.rng.randrange(len(frame.data))
                frame = Frame(frame.can_id, frame.data[:n], frame.is_extended_id, False)
                self._event(t_s, "truncate", frame.can_id, f"dlc {n}")
        if held:
            # the held frame is the (possibly corrupted) one: replace the stored copy
            self._held[-1][2] = frame
            self.stats.pending += 1
            for _ in range(copies - 1):
                out.append(Release(t_s + delay, frame))
            return out
        out += [Release(t_s + delay, frame) for _ in range(copies)]
        return out

    def _release_held(self, t_s: float, ready) -> list[Release]:
        out = [Release(t_s, h[2]) for h in self._held if ready(h)]
        if out:
            self._held = [h for h in self._held if not ready(h)]
            self.stats.pending -= len(out)
        return out

    def tick(self, t_s: float) -> list[Release]:
        """Held frames past their deadline and babble frames due by ``t_s``."""
        out = self._release_held(t_s, lambda h: h[1] <= t_s) if self._held else []
        for i, f in enumerate(self.faults):
            if f.kind != "babble":
                continue
            burst = f.burst_at(t_s)
            if burst is None:
                continue
            k, start = burst
            due = int((t_s - start) * f.rate_hz) + 1
            done = self._babble_sent.get((i, k), 0)
            for _ in range(due - done):
                frame = Frame(f.babble_id, self.rng.randbytes(8))
                self._event(t_s, "babble", f.babble_id)
                out.append(Release(t_s, frame))
            self._babble_sent[(i, k)] = max(done, due)
        return out

    def flush(self, t_s: float) -> list[Release]:
        """Everything still held (at shutdown): held frames are late, never lost."""
        return self._release_held(t_s, lambda h: True)

    def take_events(self) -> list[FaultEvent]:
        ev, self.events = self.events, []
        return ev


def counts(injectors: Iterable[FaultInjector]) -> dict:
    """Per direction: received, sent, pending, faults by kind, balance (0 = nothing lost)."""
    return {
        inj.direction: {
            "received": inj.stats.received,
            "sent": inj.stats.sent,
            "send_failed": inj.stats.send_failed,
            "pending": inj.stats.pending + inj.stats.queued,
            "faults": dict(sorted(inj.stats.faults.items())),
            "balance": inj.stats.balance(),
        }
        for inj in injectors
    }
