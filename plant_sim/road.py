"""Road grade as a function of travelled distance (psi(S_e) in eq. 8). Flat by default.

A profile is a piecewise-linear grade over position, held constant beyond its ends. Files are
CSV with the header ``position_m,grade_pct`` (grade in percent, rise/run x 100, uphill positive);
errors name the file and line.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HEADER = ["position_m", "grade_pct"]


class GradeProfileError(ValueError):
    """A grade profile is malformed."""


@dataclass(frozen=True, eq=False)
class GradeProfile:
    """Grade psi (rad) at increasing positions (m)."""

    position_m: np.ndarray
    """Breakpoints along the road, strictly increasing."""
    grade_rad: np.ndarray
    """Grade angle at each breakpoint (rad), linear in between."""
    name: str = "flat"
    """Label for reports."""

    def __post_init__(self) -> None:
        pos = np.array(self.position_m, dtype=np.float64).ravel()
        grade = np.array(self.grade_rad, dtype=np.float64).ravel()
        if pos.size == 0 or pos.size != grade.size:
            raise GradeProfileError(
                f"{self.name}: need equally many positions and grades, got {pos.size} and "
                f"{grade.size}"
            )
        if np.any(np.diff(pos) <= 0):
            raise GradeProfileError(f"{self.name}: positions must strictly increase")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(grade))):
            raise GradeProfileError(f"{self.name}: non-finite value")
        if np.any(np.abs(grade) > math.atan(0.3)):
            raise GradeProfileError(f"{self.name}: grade steeper than 30 % is not a road")
        for name, arr in (("position_m", pos), ("grade_rad", grade)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def flat(cls) -> GradeProfile:
        """A level road."""
        return cls(position_m=np.array([0.0]), grade_rad=np.array([0.0]), name="flat")

    @classmethod
    def from_percent(
        cls, position_m: np.ndarray, grade_pct: np.ndarray, name: str = "profile"
    ) -> GradeProfile:
        """Build from grades in percent (rise/run x 100)."""
        return cls(
            position_m=np.asarray(position_m, dtype=np.float64),
            grade_rad=np.arctan(np.asarray(grade_pct, dtype=np.float64) / 100.0),
            name=name,
        )

    @property
    def is_flat(self) -> bool:
        """True when the grade is zero everywhere."""
        return bool(np.all(self.grade_rad == 0.0))

    def grade_at(self, position_m: np.ndarray | float) -> np.ndarray:
        """Grade (rad) at ``position_m``."""
        return np.interp(np.asarray(position_m, np.float64), self.position_m, self.grade_rad)


def load_grade_profile(path: str | Path) -> GradeProfile:
    """Read a ``position_m,grade_pct`` CSV."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise GradeProfileError(f"{p}: cannot read grade profile ({exc})") from None
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader, [])]
    if header != HEADER:
        raise GradeProfileError(f"{p}: line 1: expected header {','.join(HEADER)}, got {header}")
    pos: list[float] = []
    grade: list[float] = []
    for line_no, row in enumerate(reader, start=2):
        if len(row) != 2:
            raise GradeProfileError(f"{p}: line {line_no}: expected 2 fields, got {row}")
        try:
            x, g = float(row[0]), float(row[1])
        except ValueError:
            raise GradeProfileError(f"{p}: line {line_no}: not a number: {row}") from None
        if not (math.isfinite(x) and math.isfinite(g)):
            raise GradeProfileError(f"{p}: line {line_no}: non-finite value: {row}")
        if pos and x <= pos[-1]:
            raise GradeProfileError(f"{p}: line {line_no}: position {x} m does not increase")
        if abs(g) > 30.0:
            raise GradeProfileError(f"{p}: line {line_no}: grade {g} % is steeper than 30 %")
        pos.append(x)
        grade.append(g)
    if not pos:
        raise GradeProfileError(f"{p}: no data rows")
    return GradeProfile.from_percent(np.array(pos), np.array(grade), name=p.stem)
