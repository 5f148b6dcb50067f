"""Drive cycles: the lead vehicle's speed trace.

Shipped cycles live in ``plant_sim/cycle_data`` (see its SOURCES.md) and are named by their file
stem; ``ftp_hudds`` is FTP-75 followed by HUDDS, the paper's training cycle. Any other cycle is a
CSV file with the header ``time_s,speed_mps`` (or ``speed_kph``/``speed_mph``); a malformed file
raises :class:`CycleError` naming the file and the line. ``a+b+c`` runs cycles (names or CSVs)
back to back: a training mix that keeps the held-out cycles out of training.
"""

from __future__ import annotations

import csv
import functools
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

HEADER = ["time_s", "speed_mps"]
#: Accepted speed columns and their exact factor to m/s (1 mph = 0.44704 m/s by definition).
SPEED_UNITS = {"speed_mps": 1.0, "speed_kph": 1.0 / 3.6, "speed_mph": 0.44704}
HEADERS_TEXT = " or ".join(f"time_s,{c}" for c in SPEED_UNITS)
COMPOSED = {"ftp_hudds": ("ftp75", "hudds")}
#: Upper bound on a plausible road speed (m/s): 300 km/h. Larger values are a unit mistake.
MAX_PLAUSIBLE_SPEED_MPS = 300.0 / 3.6


class CycleError(ValueError):
    """A drive cycle is unknown or malformed."""


@dataclass(frozen=True, eq=False)
class Cycle:
    """A speed trace: strictly increasing times from 0 s and non-negative speeds."""

    name: str
    """Shipped name or the file's stem."""
    time_s: np.ndarray
    """Sample times (s), starting at 0."""
    speed_mps: np.ndarray
    """Lead-vehicle speed at each sample (m/s); linear in between."""
    source: str
    """Where it came from (shipped resource or path)."""

    def __post_init__(self) -> None:
        for name in ("time_s", "speed_mps"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def duration_s(self) -> float:
        """Last sample time."""
        return float(self.time_s[-1])

    @property
    def distance_m(self) -> float:
        """Trapezoidal distance of the trace."""
        v, t = self.speed_mps, self.time_s
        return float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)))

    @property
    def max_speed_mps(self) -> float:
        """Highest speed of the trace."""
        return float(self.speed_mps.max())


def shipped_cycle_names() -> list[str]:
    """Names accepted by :func:`load_cycle` besides paths (sorted, composed ones included)."""
    data = resources.files("plant_sim") / "cycle_data"
    names = {p.name[:-4] for p in data.iterdir() if p.name.endswith(".csv")}
    return sorted(names | set(COMPOSED))


def parse_cycle_csv(text: str, source: str, name: str) -> Cycle:
    """Parse cycle CSV text; errors name ``source`` and the 1-based line.

    The header is ``time_s,speed_mps``, ``time_s,speed_kph`` or ``time_s,speed_mph`` (speeds
    converted exactly to m/s). A UTF-8 byte-order mark (Excel's "CSV UTF-8") and blank lines at
    the end of the file are accepted; a blank line between samples is an error."""
    lines = text.removeprefix("\ufeff").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise CycleError(f"{source}: line 1: empty file, expected header {HEADERS_TEXT}")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    if len(header) != 2 or header[0] != HEADER[0] or header[1] not in SPEED_UNITS:
        raise CycleError(f"{source}: line 1: expected header {HEADERS_TEXT}, got {header}")
    to_mps = SPEED_UNITS[header[1]]
    times: list[float] = []
    speeds: list[float] = []
    for line_no, row in enumerate(reader, start=2):
        if not row or all(not field.strip() for field in row):
            raise CycleError(f"{source}: line {line_no}: empty line")
        if len(row) != 2:
            raise CycleError(f"{source}: line {line_no}: expected 2 fields, got {len(row)}: {row}")
        try:
            t, v = float(row[0]), float(row[1]) * to_mps
        except ValueError:
            raise CycleError(f"{source}: line {line_no}: not a number: {row}") from None
        if not (math.isfinite(t) and math.isfinite(v)):
            raise CycleError(f"{source}: line {line_no}: non-finite value: {row}")
        if v < 0:
            raise CycleError(f"{source}: line {line_no}: negative speed {v} m/s")
        if v > MAX_PLAUSIBLE_SPEED_MPS:
            raise CycleError(
                f"{source}: line {line_no}: speed {v} m/s is above 300 km/h "
                f"(wrong unit? the header says {header[1]})"
            )
        if not times and t != 0.0:
            raise CycleError(f"{source}: line {line_no}: the first time must be 0 s, got {t}")
        if times and t <= times[-1]:
            raise CycleError(
                f"{source}: line {line_no}: time {t} s does not increase (previous {times[-1]} s)"
            )
        times.append(t)
        speeds.append(v)
    if len(times) < 2:
        raise CycleError(f"{source}: needs at least 2 samples, got {len(times)}")
    return Cycle(name=name, time_s=np.array(times), speed_mps=np.array(speeds), source=source)


def concatenate(name: str, parts: list[Cycle]) -> Cycle:
    """Run cycles back to back; each next part starts 1 s after the previous one ends."""
    times, speeds = [parts[0].time_s], [parts[0].speed_mps]
    offset = parts[0].duration_s
    for part in parts[1:]:
        offset += 1.0
        times.append(part.time_s + offset)
        speeds.append(part.speed_mps)
        offset += part.duration_s
    return Cycle(
        name=name,
        time_s=np.concatenate(times),
        speed_mps=np.concatenate(speeds),
        source=" + ".join(p.source for p in parts),
    )


@functools.cache
def _load_shipped(name: str) -> Cycle:
    if name in COMPOSED:
        return concatenate(name, [_load_shipped(part) for part in COMPOSED[name]])
    ref = resources.files("plant_sim") / "cycle_data" / f"{name}.csv"
    return parse_cycle_csv(ref.read_text("utf-8"), f"plant_sim/cycle_data/{name}.csv", name)


def load_cycle(name_or_path: str | Path) -> Cycle:
    """A shipped cycle by name (``ftp_hudds``, ``artemis_urban``, …) or a CSV path."""
    text = str(name_or_path)
    if text in shipped_cycle_names():
        return _load_shipped(text)
    if "+" in text and not Path(text).exists():
        names = text.split("+")
        if any(not n for n in names):
            raise CycleError(f"cycle mix {text!r}: empty part (write a+b, not a++b or a+)")
        return concatenate(text, [load_cycle(n) for n in names])
    path = Path(text)
    if path.suffix.lower() == ".csv" or path.exists():
        if not path.is_file():
            raise CycleError(f"{path}: no such cycle file")
        try:
            content = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise CycleError(f"{path}: not a UTF-8 text file ({exc})") from None
        return parse_cycle_csv(content, str(path), path.stem)
    raise CycleError(
        f"unknown cycle {text!r}: give a shipped name ({', '.join(shipped_cycle_names())}) "
        f"or a path to a CSV with the header {HEADERS_TEXT}"
    )
