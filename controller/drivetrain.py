"""Drivetrain kinematics the ECU knows: gear ratios, engine speed from road speed, shifting rules.

The controller converts its wheel-torque action into an engine torque request through the
current gear, and must never ask for a shift that would put the engine outside its speed band.
The plant applies exactly the same rule when it overrides an infeasible request, so both sides
use the functions here (the plant's compiled kernel calls :func:`shift_feasibility` itself).

Shift commands are ``-1`` (down one gear), ``0`` (hold) and ``+1`` (up one gear), as in the paper;
masks are ordered ``(down, hold, up)`` so that ``mask[:, u + 1]`` is the mask of command ``u``.

Feasibility rule (the plant's "vehicle system enforces operable actions"):

* no shift while a shift is in process (the plant also refuses one during its dwell time after a
  shift, ``PlantParams.min_shift_interval_s``; callers pass that as ``shift_in_process`` too);
* a downshift is feasible if the gear exists and the engine speed in the lower gear would not
  exceed ``max_speed_rpm``;
* an upshift is feasible if the gear exists and the engine speed in the higher gear would not
  fall below ``idle_speed_rpm``;
* hold is always feasible.

A downshift below idle speed is allowed on purpose: at a standstill every gear is "below idle"
(the clutch slips), and the truck must still be able to change down to a launch gear.

Every function here is pure and written with numpy ufuncs only, so it works on numpy arrays and on
plain floats, and compiles unchanged under numba (the plant's kernel uses the same source).
"""

from __future__ import annotations

import csv
import functools
import itertools
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

#: Shift commands (paper: u_g in {-1, 0, 1}).
SHIFT_DOWN = -1
SHIFT_HOLD = 0
SHIFT_UP = 1

#: rad/s -> rpm
RAD_S_TO_RPM = 60.0 / (2.0 * math.pi)

#: Eaton Fuller RTLO-12610B 10-speed overdrive gearbox ratios (ADVISOR ``TX_RTLO12610B.m``).
RTLO_12610B_RATIOS: tuple[float, ...] = (
    11.706,
    8.20,
    6.06,
    4.49,
    3.32,
    2.46,
    1.82,
    1.35,
    1.00,
    0.74,
)
#: Eaton DS-402 rear axle ratio paired with that gearbox in the same ADVISOR file.
RTLO_12610B_FINAL_DRIVE = 4.33
RTLO_12610B_MODEL = "Eaton Fuller RTLO-12610B (10-speed overdrive)"


class DrivetrainError(ValueError):
    """A drivetrain specification or the transmission data file is invalid."""


@dataclass(frozen=True)
class DrivetrainSpec:
    """Gearbox, axle and wheel: everything needed to relate road speed to engine speed."""

    gear_ratios: tuple[float, ...] = RTLO_12610B_RATIOS
    """Gearbox ratios, gear 1 first (input speed / output speed). Default: RTLO-12610B."""
    final_drive_ratio: float = RTLO_12610B_FINAL_DRIVE
    """Rear-axle ratio (propeller shaft speed / wheel speed). Default 4.33 (Eaton DS-402)."""
    driveline_efficiency: float = 0.90
    """Constant gearbox x axle efficiency. ADVISOR uses 0.92 for the gearbox alone; 0.90 adds a
    ~98 % axle. Applied as ``T_wheel = T_engine * i * eta`` when driving and
    ``T_wheel = T_engine * i / eta`` when the engine brakes (losses always oppose power flow)."""
    wheel_radius_m: float = 0.498
    """Dynamic wheel radius r_w (paper Table 1)."""
    idle_speed_rpm: float = 600.0
    """Engine idle speed (VECTO ``IdlingSpeed``): the lower end of the engaged speed band."""
    max_speed_rpm: float = 2500.0
    """Governed maximum engine speed used for shift feasibility: the start of the full-load
    curve's governor droop (711 N·m at 2500 rpm falling to 0 N·m at 2600 rpm)."""

    def __post_init__(self) -> None:
        ratios = tuple(float(r) for r in self.gear_ratios)
        if len(ratios) < 2:
            raise DrivetrainError(f"gear_ratios needs at least 2 gears, got {self.gear_ratios!r}")
        if any(not (r > 0.0 and math.isfinite(r)) for r in ratios):
            raise DrivetrainError(f"gear_ratios must be positive and finite: {self.gear_ratios!r}")
        if any(b >= a for a, b in itertools.pairwise(ratios)):
            raise DrivetrainError(
                f"gear_ratios must strictly decrease from gear 1 upwards: {self.gear_ratios!r}"
            )
        object.__setattr__(self, "gear_ratios", ratios)
        if not (self.final_drive_ratio > 0.0 and math.isfinite(self.final_drive_ratio)):
            raise DrivetrainError(f"final_drive_ratio must be > 0, got {self.final_drive_ratio!r}")
        if not (0.0 < self.driveline_efficiency <= 1.0):
            raise DrivetrainError(
                f"driveline_efficiency must be in (0, 1], got {self.driveline_efficiency!r}"
            )
        if not (self.wheel_radius_m > 0.0 and math.isfinite(self.wheel_radius_m)):
            raise DrivetrainError(f"wheel_radius_m must be > 0, got {self.wheel_radius_m!r}")
        if not (0.0 < self.idle_speed_rpm < self.max_speed_rpm):
            raise DrivetrainError(
                f"need 0 < idle_speed_rpm < max_speed_rpm, got {self.idle_speed_rpm!r} and "
                f"{self.max_speed_rpm!r}"
            )

    @property
    def num_gears(self) -> int:
        """Number of forward gears."""
        return len(self.gear_ratios)

    @functools.cached_property
    def total_ratios(self) -> np.ndarray:
        """Gearbox x final drive ratio per gear, index 0 = gear 1 (read-only)."""
        ratios = np.asarray(self.gear_ratios, dtype=np.float64) * self.final_drive_ratio
        ratios.setflags(write=False)
        return ratios

    @functools.cached_property
    def total_ratio_floats(self) -> tuple[float, ...]:
        """:attr:`total_ratios` as Python floats, for the controller's one-vehicle hot path."""
        return tuple(float(x) for x in self.total_ratios)

    def total_ratio(self, gear: np.ndarray | int) -> np.ndarray:
        """Overall ratio engine speed / wheel speed for ``gear`` (1-based; clipped into range)."""
        idx = np.minimum(np.maximum(np.asarray(gear, dtype=np.int64), 1), self.num_gears) - 1
        return self.total_ratios[idx]

    def engine_speed_rpm(self, speed_mps: np.ndarray | float, gear: np.ndarray | int) -> np.ndarray:
        """Engine speed with the clutch closed in ``gear`` at road speed ``speed_mps``."""
        return kinematic_engine_speed_rpm(
            np.asarray(speed_mps, dtype=np.float64), self.total_ratio(gear), self.wheel_radius_m
        )

    def output_shaft_speed_rpm(self, speed_mps: np.ndarray | float) -> np.ndarray:
        """Gearbox output (propeller) shaft speed, as broadcast in ETC1 SPN 191."""
        return kinematic_engine_speed_rpm(
            np.asarray(speed_mps, dtype=np.float64), self.final_drive_ratio, self.wheel_radius_m
        )

    def gear_idle_speed_mps(self) -> np.ndarray:
        """Road speed at which the engine reaches idle in each gear (below it the clutch slips)."""
        return self.idle_speed_rpm / RAD_S_TO_RPM * self.wheel_radius_m / self.total_ratios

    def feasible_shift_mask(
        self,
        speed_mps: np.ndarray,
        gear: np.ndarray,
        shift_in_process: np.ndarray | bool = False,
    ) -> np.ndarray:
        """Boolean mask ``[N, 3]`` (down, hold, up) of the shift commands the vehicle accepts."""
        speed = np.atleast_1d(np.asarray(speed_mps, dtype=np.float64))
        g = np.atleast_1d(np.asarray(gear, dtype=np.int64))
        sip = np.broadcast_to(np.asarray(shift_in_process, dtype=bool), speed.shape)
        down, up = shift_feasibility(
            speed,
            g,
            sip,
            self.total_ratios,
            self.wheel_radius_m,
            self.idle_speed_rpm,
            self.max_speed_rpm,
        )
        return np.stack([down, np.ones_like(down), up], axis=-1)

    def feasible_shift_one(
        self, speed_mps: float, gear: int, shift_in_process: bool
    ) -> tuple[bool, bool]:
        """(down_ok, up_ok) of :meth:`feasible_shift_mask` for one vehicle in plain floats.

        The controller runs one vehicle per cycle, where numpy's per-call overhead is most of
        the cost; this is :func:`shift_feasibility` with the same operations in the same order
        (bit-identical decisions). ``gear`` must already be a forward gear (1..num_gears).
        """
        ratios = self.total_ratio_floats
        n_gears = len(ratios)
        r_w = self.wheel_radius_m
        speed_down = speed_mps / r_w * ratios[max(gear - 2, 0)] * RAD_S_TO_RPM
        speed_up = speed_mps / r_w * ratios[min(gear, n_gears - 1)] * RAD_S_TO_RPM
        free = not shift_in_process
        down_ok = free and gear > 1 and speed_down <= self.max_speed_rpm
        up_ok = free and gear < n_gears and speed_up >= self.idle_speed_rpm
        return down_ok, up_ok


def kinematic_engine_speed_rpm(
    speed_mps: np.ndarray | float, total_ratio: np.ndarray | float, wheel_radius_m: float
) -> np.ndarray | float:
    """Engine speed (rpm) with the clutch closed: ``v / r_w * i_total`` in rpm."""
    return speed_mps / wheel_radius_m * total_ratio * RAD_S_TO_RPM


def shift_feasibility(
    speed_mps,
    gear,
    shift_in_process,
    total_ratios: np.ndarray,
    wheel_radius_m: float,
    idle_speed_rpm: float,
    max_speed_rpm: float,
):
    """(down_ok, up_ok) for 1-based ``gear`` at ``speed_mps``; see the module docstring.

    Works elementwise on arrays (numpy) and on scalars (numba kernel). ``total_ratios`` is the
    per-gear overall ratio, index 0 = gear 1.
    """
    n_gears = total_ratios.shape[0]
    lower = np.maximum(gear - 2, 0)
    upper = np.minimum(gear, n_gears - 1)
    speed_down = speed_mps / wheel_radius_m * total_ratios[lower] * RAD_S_TO_RPM
    speed_up = speed_mps / wheel_radius_m * total_ratios[upper] * RAD_S_TO_RPM
    free = np.logical_not(shift_in_process)
    down_ok = free & (gear > 1) & (speed_down <= max_speed_rpm)
    up_ok = free & (gear < n_gears) & (speed_up >= idle_speed_rpm)
    return down_ok, up_ok


def load_gearbox(model: str = RTLO_12610B_MODEL) -> DrivetrainSpec:
    """Build a :class:`DrivetrainSpec` from the shipped ``transmission.csv`` for ``model``.

    The other fields keep their defaults. Raises :class:`DrivetrainError` naming the file and
    line for a malformed row, or listing the available models for an unknown one.
    """
    ratios: dict[str, dict[str, float]] = {}
    ref = resources.files("controller") / "data" / "transmission.csv"
    with ref.open("r", encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header != ["model", "gear", "ratio"]:
            raise DrivetrainError(f"{ref}: line 1: expected header model,gear,ratio, got {header}")
        for line_no, row in enumerate(reader, start=2):
            if len(row) != 3:
                raise DrivetrainError(f"{ref}: line {line_no}: expected 3 fields, got {row}")
            try:
                ratios.setdefault(row[0], {})[row[1]] = float(row[2])
            except ValueError as exc:
                raise DrivetrainError(f"{ref}: line {line_no}: bad ratio {row[2]!r}") from exc
    if model not in ratios:
        raise DrivetrainError(f"unknown gearbox {model!r}; {ref} has {sorted(ratios)}")
    rows = ratios[model]
    gears = sorted(int(k) for k in rows if k != "final_drive")
    if gears != list(range(1, len(gears) + 1)) or "final_drive" not in rows:
        raise DrivetrainError(f"{ref}: {model!r} needs gears 1..n and a final_drive row")
    return DrivetrainSpec(
        gear_ratios=tuple(rows[str(g)] for g in gears), final_drive_ratio=rows["final_drive"]
    )
