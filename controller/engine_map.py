"""The VECTO 220 kW diesel engine: fuel map, full-load and motoring curves, idle and governed speed.

The baseline shift strategy needs the fuel map (the paper's baseline has "full knowledge of the
engine's fuel efficiency map"), and the plant needs it to burn fuel. Both use :class:`EngineMap`.

Building the interpolant (once, in :func:`build_engine_map`):

* The VECTO map is scattered: 12 speed lines (600 … 2600 rpm) with 2–15 torque points each.
  Along each speed line fuel is linear in torque between the points (VECTO's lines are close to
  Willans lines); above a line's highest point the last segment's slope is continued, so that
  speeds between two lines whose full-load torques differ still get a value; below a line's
  lowest point (its fuel cut-off point) fuel is 0.
* Between speed lines, fuel is linear in speed at constant torque.
* That surface is sampled once onto a regular grid (10 rpm x 5 N·m), and lookups are bilinear on
  that grid: O(1), vectorised, and identical in the plant's compiled kernel.
* Bounds: torque is clipped to the full-load curve (the map is never evaluated above it), and at
  or below the motoring curve the fuel rate is exactly 0 (overrun fuel cut-off).

Governed maximum speed: the full-load curve is 711 N·m at 2500 rpm and 0 N·m at 2600 rpm, i.e.
the governor droop lies between them. ``max_speed_rpm = 2500`` is the speed the shift logic must
not exceed; the engine itself can still run up to 2600 rpm (no-load governed speed), with the
full-load torque falling linearly to 0 there. Above 2600 rpm it produces no positive torque.

All torques are net (brake) torques at the flywheel. J1939's "% torque" signals are indicated
torques; the CAN layer adds the nominal friction torque (``-motoring``) when it encodes them.
"""

from __future__ import annotations

import bisect
import csv
import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

#: Diesel density used for every volume conversion (MPG, L/100 km, J1939 LFE1 L/h):
#: VECTO's reference fuel "Diesel CI" (B7), 836 kg/m^3. EN 590 allows 820-845 kg/m^3.
DIESEL_DENSITY_KG_PER_L = 0.836

#: Torques within this margin above the motoring curve count as overrun (fuel cut-off). Without
#: it the cut-off is a knife edge: a request equal to the motoring torque, computed along two
#: paths that round differently, would burn either nothing or a trace of fuel.
CUTOFF_TOLERANCE_NM = 1e-6

#: Regular grid on which the interpolant is sampled.
GRID_SPEED_STEP_RPM = 10.0
GRID_TORQUE_STEP_NM = 5.0


class EngineMapError(ValueError):
    """An engine data file is malformed (the message names the file and line)."""


@dataclass(frozen=True, eq=False)
class EngineMap:
    """Fuel map and torque curves of one engine. Arrays are read-only; build with
    :func:`load_engine_map` (the shipped VECTO engine) or :func:`build_engine_map`."""

    name: str
    """Human-readable model name."""
    curve_speed_rpm: np.ndarray
    """Breakpoints of the full-load and motoring curves (rpm, increasing)."""
    full_load_torque_curve_nm: np.ndarray
    """Maximum net torque at each breakpoint (N·m)."""
    motoring_torque_curve_nm: np.ndarray
    """Motoring (drag) torque at each breakpoint, negative (N·m)."""
    grid_speed_rpm: np.ndarray
    """Regular speed axis of :attr:`fuel_grid_gps` (rpm)."""
    grid_torque_nm: np.ndarray
    """Regular torque axis of :attr:`fuel_grid_gps` (N·m)."""
    fuel_grid_gps: np.ndarray
    """Fuel rate (g/s) sampled on ``grid_speed_rpm x grid_torque_nm``; 0 at/below motoring."""
    idle_speed_rpm: float = 600.0
    """Idle speed (VECTO ``IdlingSpeed``)."""
    max_speed_rpm: float = 2500.0
    """Governed maximum speed for shifting (start of the governor droop)."""
    inertia_kgm2: float = 3.789
    """Rotating inertia of engine + flywheel (VECTO ``Inertia``)."""
    rated_power_w: float = 220000.0
    """Rated power (VECTO ``RatedPower``)."""

    def __post_init__(self) -> None:
        for name in (
            "curve_speed_rpm",
            "full_load_torque_curve_nm",
            "motoring_torque_curve_nm",
            "grid_speed_rpm",
            "grid_torque_nm",
            "fuel_grid_gps",
        ):
            arr = np.array(getattr(self, name), dtype=np.float64)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if np.any(np.diff(self.curve_speed_rpm) <= 0):
            raise EngineMapError(f"{self.name}: curve speeds must increase")
        if self.fuel_grid_gps.shape != (self.grid_speed_rpm.size, self.grid_torque_nm.size):
            raise EngineMapError(f"{self.name}: fuel grid shape does not match its axes")
        if not (0 < self.idle_speed_rpm < self.max_speed_rpm <= self.curve_speed_rpm[-1]):
            raise EngineMapError(
                f"{self.name}: need 0 < idle ({self.idle_speed_rpm}) < max "
                f"({self.max_speed_rpm}) <= last curve speed ({self.curve_speed_rpm[-1]})"
            )

    # ------------------------------------------------------------------ curves
    @property
    def max_curve_speed_rpm(self) -> float:
        """Highest speed of the curves: the no-load governed speed (full-load torque 0)."""
        return float(self.curve_speed_rpm[-1])

    def full_load_torque_nm(self, speed_rpm: np.ndarray | float) -> np.ndarray:
        """Maximum net torque at ``speed_rpm``; 0 above the no-load governed speed."""
        s = np.asarray(speed_rpm, dtype=np.float64)
        fl = np.interp(s, self.curve_speed_rpm, self.full_load_torque_curve_nm)
        return np.where(s > self.curve_speed_rpm[-1], 0.0, fl)

    def motoring_torque_nm(self, speed_rpm: np.ndarray | float) -> np.ndarray:
        """Drag torque (negative) of the unfuelled engine at ``speed_rpm`` (clamped curve)."""
        return np.interp(
            np.asarray(speed_rpm, dtype=np.float64),
            self.curve_speed_rpm,
            self.motoring_torque_curve_nm,
        )

    @functools.cached_property
    def _motoring_curve(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return tuple(map(float, self.curve_speed_rpm)), tuple(
            map(float, self.motoring_torque_curve_nm)
        )

    def motoring_torque_one(self, speed_rpm: float) -> float:
        """:meth:`motoring_torque_nm` for one speed in plain floats (the controller's hot path);
        bit-identical to ``np.interp`` (see :func:`interp_one`)."""
        xp, fp = self._motoring_curve
        return interp_one(speed_rpm, xp, fp)

    def max_power_w(self) -> float:
        """Peak of the full-load power curve (W), searched on a 1 rpm grid."""
        s = np.arange(self.curve_speed_rpm[0], self.curve_speed_rpm[-1] + 1.0)
        return float(np.max(self.full_load_torque_nm(s) * s / 60.0 * 2.0 * np.pi))

    # -------------------------------------------------------------------- fuel
    def fuel_rate_gps(
        self, speed_rpm: np.ndarray | float, torque_nm: np.ndarray | float
    ) -> np.ndarray:
        """Fuel mass flow (g/s) at the operating point, torque clipped to the full-load curve.

        At or below the motoring torque the engine is on overrun and burns nothing.
        """
        s = np.asarray(speed_rpm, dtype=np.float64)
        t = np.minimum(np.asarray(torque_nm, dtype=np.float64), self.full_load_torque_nm(s))
        fuel = bilinear_lookup(
            self.fuel_grid_gps,
            self.grid_speed_rpm[0],
            GRID_SPEED_STEP_RPM,
            self.grid_torque_nm[0],
            GRID_TORQUE_STEP_NM,
            s,
            t,
        )
        return np.where(t <= self.motoring_torque_nm(s) + CUTOFF_TOLERANCE_NM, 0.0, fuel)

    @functools.cached_property
    def max_fuel_rate_gps(self) -> float:
        """Largest fuel rate on the full-load curve (the reward's mdot_f,max)."""
        s = np.arange(self.curve_speed_rpm[0], self.curve_speed_rpm[-1] + 1.0)
        return float(np.max(self.fuel_rate_gps(s, self.full_load_torque_nm(s))))

    def bsfc_g_per_kwh(
        self, speed_rpm: np.ndarray | float, torque_nm: np.ndarray | float
    ) -> np.ndarray:
        """Brake-specific fuel consumption (g/kWh); NaN where the power is not positive."""
        s = np.asarray(speed_rpm, dtype=np.float64)
        t = np.asarray(torque_nm, dtype=np.float64)
        power_kw = t * s / 60.0 * 2.0 * np.pi / 1000.0
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(power_kw > 0, self.fuel_rate_gps(s, t) * 3600.0 / power_kw, np.nan)


def bilinear_lookup(grid, x0, dx, y0, dy, x, y):
    """Bilinear interpolation on a regular grid ``grid[i, j] = f(x0 + i dx, y0 + j dy)``.

    Inputs outside the grid are clamped to its edge. Vectorised numpy version; the plant's kernel
    has a scalar twin that tests check against this one.
    """
    nx, ny = grid.shape
    fx = np.minimum(np.maximum((x - x0) / dx, 0.0), nx - 1.0)
    fy = np.minimum(np.maximum((y - y0) / dy, 0.0), ny - 1.0)
    i = np.minimum(fx.astype(np.int64), nx - 2)
    j = np.minimum(fy.astype(np.int64), ny - 2)
    wx = fx - i
    wy = fy - j
    flat = grid.reshape(-1)
    k = i * ny + j
    return (flat.take(k) * (1.0 - wx) + flat.take(k + ny) * wx) * (1.0 - wy) + (
        flat.take(k + 1) * (1.0 - wx) + flat.take(k + ny + 1) * wx
    ) * wy


# ------------------------------------------------------------------------------ building
def _line_fuel(torques: np.ndarray, fuels: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Fuel along one speed line: piecewise linear, 0 below the first point, last slope above."""
    out = np.interp(query, torques, fuels, left=0.0)
    if torques.size >= 2:
        slope = (fuels[-1] - fuels[-2]) / (torques[-1] - torques[-2])
        above = query > torques[-1]
        out = np.where(above, fuels[-1] + slope * (query - torques[-1]), out)
    return out


def build_engine_map(
    name: str,
    map_points: np.ndarray,
    curve: np.ndarray,
    *,
    idle_speed_rpm: float,
    max_speed_rpm: float,
    inertia_kgm2: float,
    rated_power_w: float,
) -> EngineMap:
    """Build the interpolant from scattered points.

    ``map_points`` is ``[P, 3]`` (speed rpm, torque N·m, fuel g/s), ``curve`` is ``[K, 3]``
    (speed rpm, full-load N·m, motoring N·m). See the module docstring for the method.
    """
    pts = np.asarray(map_points, dtype=np.float64)
    cur = np.asarray(curve, dtype=np.float64)
    line_speeds = np.unique(pts[:, 0])
    lines = []
    for s in line_speeds:
        sel = pts[pts[:, 0] == s]
        order = np.argsort(sel[:, 1])
        torques, fuels = sel[order, 1], sel[order, 2]
        if np.any(np.diff(torques) <= 0):
            raise EngineMapError(f"{name}: duplicate torque points at {s} rpm")
        lines.append((torques, fuels))

    grid_speed = np.arange(cur[0, 0], cur[-1, 0] + 0.5 * GRID_SPEED_STEP_RPM, GRID_SPEED_STEP_RPM)
    t_lo = np.floor(cur[:, 2].min() / GRID_TORQUE_STEP_NM) * GRID_TORQUE_STEP_NM
    t_hi = np.ceil(cur[:, 1].max() / GRID_TORQUE_STEP_NM) * GRID_TORQUE_STEP_NM
    grid_torque = np.arange(t_lo, t_hi + 0.5 * GRID_TORQUE_STEP_NM, GRID_TORQUE_STEP_NM)

    line_values = np.stack([_line_fuel(t, f, grid_torque) for t, f in lines])  # [L, T]
    grid = np.empty((grid_speed.size, grid_torque.size))
    for k in range(grid_torque.size):
        grid[:, k] = np.interp(grid_speed, line_speeds, line_values[:, k])
    motoring = np.interp(grid_speed, cur[:, 0], cur[:, 2])
    grid = np.where(grid_torque[None, :] <= motoring[:, None], 0.0, np.maximum(grid, 0.0))
    return EngineMap(
        name=name,
        curve_speed_rpm=cur[:, 0],
        full_load_torque_curve_nm=cur[:, 1],
        motoring_torque_curve_nm=cur[:, 2],
        grid_speed_rpm=grid_speed,
        grid_torque_nm=grid_torque,
        fuel_grid_gps=grid,
        idle_speed_rpm=idle_speed_rpm,
        max_speed_rpm=max_speed_rpm,
        inertia_kgm2=inertia_kgm2,
        rated_power_w=rated_power_w,
    )


def read_numeric_csv(path: Path | str, text: str, columns: list[str]) -> np.ndarray:
    """Parse a CSV with exactly ``columns`` into a float array; errors name file and line."""
    rows = csv.reader(text.splitlines())
    header = next(rows, None)
    if header != columns:
        raise EngineMapError(f"{path}: line 1: expected header {','.join(columns)}, got {header}")
    out = []
    for line_no, row in enumerate(rows, start=2):
        if not row:
            continue
        if len(row) != len(columns):
            raise EngineMapError(
                f"{path}: line {line_no}: expected {len(columns)} fields, got {len(row)}"
            )
        try:
            values = [float(v) for v in row]
        except ValueError as exc:
            raise EngineMapError(f"{path}: line {line_no}: not a number in {row}") from exc
        if not all(np.isfinite(values)):
            raise EngineMapError(f"{path}: line {line_no}: non-finite value in {row}")
        out.append(values)
    if not out:
        raise EngineMapError(f"{path}: no data rows")
    return np.asarray(out, dtype=np.float64)


def read_engine_info(engine: str = "engine") -> dict[str, str]:
    """The ``key -> value`` rows of ``engine_info.csv`` for ``engine`` (or ``engine175``)."""
    ref = resources.files("controller") / "data" / "engine_info.csv"
    info: dict[str, str] = {}
    for line_no, row in enumerate(csv.reader(ref.read_text("utf-8").splitlines()), start=1):
        if line_no == 1:
            if row != ["engine", "key", "value", "unit"]:
                raise EngineMapError(f"{ref}: line 1: unexpected header {row}")
            continue
        if len(row) != 4:
            raise EngineMapError(f"{ref}: line {line_no}: expected 4 fields, got {row}")
        if row[0] == engine:
            info[row[1]] = row[2]
    if not info:
        raise EngineMapError(f"{ref}: no rows for engine {engine!r}")
    return info


@functools.cache
def interp_one(x: float, xp: tuple[float, ...], fp: tuple[float, ...]) -> float:
    """``np.interp(x, xp, fp)`` for one value, without numpy's per-call cost (~2 us here).

    The same formula as numpy's loop (clamp outside, ``fp[j]`` on a breakpoint, else
    ``slope * (x - xp[j]) + fp[j]``), so the result is bit-identical; a NaN goes to numpy.
    """
    if x != x:
        return float(np.interp(x, xp, fp))
    if x > xp[-1]:
        return fp[-1]
    if x < xp[0]:
        return fp[0]
    j = bisect.bisect_right(xp, x) - 1
    if j == len(xp) - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


def load_engine_map() -> EngineMap:
    """The shipped VECTO "Generic 220kW 7.7l Engine", built once per process."""
    data = resources.files("controller") / "data"
    fuel_ref = data / "engine_fuel_map.csv"
    curve_ref = data / "engine_full_load.csv"
    points = read_numeric_csv(
        fuel_ref, fuel_ref.read_text("utf-8"), ["speed_rpm", "torque_nm", "fuel_g_per_s"]
    )
    curve = read_numeric_csv(
        curve_ref,
        curve_ref.read_text("utf-8"),
        ["speed_rpm", "max_torque_nm", "motoring_torque_nm"],
    )
    info = read_engine_info("engine")
    return build_engine_map(
        info["model_name"],
        points,
        curve,
        idle_speed_rpm=float(info["idle_speed"]),
        max_speed_rpm=2500.0,
        inertia_kgm2=float(info["inertia"]),
        rated_power_w=float(info["rated_power"]),
    )
