"""Vehicle parameters shared by the plant and the controller's baseline (paper Table 1).

The baseline converts the driver's desired acceleration into a wheel torque with the road-load
and effective-mass model below, so the controller process needs these numbers without importing
``plant_sim``. The plant builds its physics from the same :class:`VehicleSpec`, so a change here
moves both. The controller's copy is its *nominal* belief: a plant can be given a different
mass (e.g. a loaded truck) while the controller keeps the nominal one.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from controller.drivetrain import DrivetrainSpec


class VehicleSpecError(ValueError):
    """A vehicle parameter is out of its physical range."""


@dataclass(frozen=True)
class VehicleSpec:
    """Longitudinal-dynamics parameters of the truck (SI units)."""

    mass_kg: float = 9070.0
    """Vehicle mass (paper Table 1)."""
    frontal_area_m2: float = 7.71
    """Frontal area A_f (paper Table 1)."""
    drag_coefficient: float = 0.8
    """Aerodynamic drag coefficient C_d (paper Table 1)."""
    rolling_resistance_coefficient: float = 0.015
    """Rolling-resistance coefficient C_r (paper Table 1)."""
    air_density_kgpm3: float = 1.2
    """Air density rho: dry air at about 20 °C and sea level (ISA 15 °C gives 1.225)."""
    gravity_mps2: float = 9.81
    """Gravitational acceleration g."""
    wheel_inertia_kgm2: float = 89.4
    """All wheels, tyres and hubs together: 6 wheels (single front axle, twin-tyred rear axle)
    x 14.9 kg·m², VECTO's generic value per 315/70 R22.5 wheel. Equivalent to ~360 kg."""
    engine_inertia_kgm2: float = 3.789
    """Engine + flywheel (VECTO ``Inertia`` of the 220 kW engine). Seen at the wheels through
    (i_g i_fd / r_w)^2 while the clutch is closed: ~39 t in 1st gear, ~160 kg in 10th."""
    drivetrain: DrivetrainSpec = field(default_factory=DrivetrainSpec)
    """Gearbox, axle and wheel radius (r_w = 0.498 m, paper Table 1)."""

    def __post_init__(self) -> None:
        positive = (
            "mass_kg",
            "frontal_area_m2",
            "drag_coefficient",
            "air_density_kgpm3",
            "gravity_mps2",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise VehicleSpecError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("rolling_resistance_coefficient", "wheel_inertia_kgm2", "engine_inertia_kgm2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise VehicleSpecError(f"{name} must be >= 0 and finite, got {value!r}")
        if not isinstance(self.drivetrain, DrivetrainSpec):
            raise VehicleSpecError(f"drivetrain must be a DrivetrainSpec, got {self.drivetrain!r}")

    @property
    def wheel_radius_m(self) -> float:
        """Dynamic wheel radius (from the drivetrain)."""
        return self.drivetrain.wheel_radius_m

    @property
    def drag_area_m2(self) -> float:
        """C_d x A_f."""
        return self.drag_coefficient * self.frontal_area_m2

    def effective_mass_table_kg(self) -> np.ndarray:
        """``[num_gears, 2]`` effective mass: column 0 clutch open/slipping, 1 clutch closed.

        M_eff = m + J_wheels / r^2 (+ J_engine (i_g i_fd)^2 / r^2 with the clutch closed).
        Read-only, computed once per spec.
        """
        return self._effective_mass_table

    @functools.cached_property
    def _effective_mass_table(self) -> np.ndarray:
        r = self.wheel_radius_m
        base = self.mass_kg + self.wheel_inertia_kgm2 / r**2
        engine = self.engine_inertia_kgm2 * (self.drivetrain.total_ratios / r) ** 2
        table = np.stack([np.full_like(engine, base), base + engine], axis=1)
        table.setflags(write=False)
        return table

    def effective_mass_kg(
        self, gear: np.ndarray | int, clutch_engaged: np.ndarray | bool = True
    ) -> np.ndarray:
        """Effective mass for 1-based ``gear`` (vectorised)."""
        g = np.minimum(np.maximum(np.asarray(gear, dtype=np.int64), 1), self.drivetrain.num_gears)
        return self._effective_mass_table[g - 1, np.asarray(clutch_engaged, dtype=np.int64)]

    def road_load_force_n(
        self,
        speed_mps: np.ndarray | float,
        grade_rad: np.ndarray | float = 0.0,
        rolling: np.ndarray | bool = True,
    ) -> np.ndarray:
        """Resistance force (N) opposing forward motion: rolling + aerodynamic + grade (eq. 8).

        ``rolling`` selects where rolling resistance acts (it is static friction at rest, so a
        caller at standstill with no drive passes False).
        """
        return road_load_force_n(
            np.asarray(speed_mps, dtype=np.float64),
            np.asarray(grade_rad, dtype=np.float64),
            np.asarray(rolling, dtype=np.float64),
            self.mass_kg,
            self.gravity_mps2,
            self.rolling_resistance_coefficient,
            self.air_density_kgpm3,
            self.drag_area_m2,
        )


def road_load_force_n(
    speed_mps,
    grade_rad,
    rolling,
    mass_kg: float,
    gravity_mps2: float,
    rolling_coefficient: float,
    air_density_kgpm3: float,
    drag_area_m2: float,
):
    """R_r + R_a + R_g of eq. (8), positive when it opposes forward motion.

    R_r = m g C_r cos(psi) (times ``rolling`` in {0, 1}), R_a = rho C_d A_f v^2 / 2,
    R_g = m g sin(psi). Elementwise; also compiled by the plant's numba kernel.
    """
    weight = mass_kg * gravity_mps2
    return (
        weight * rolling_coefficient * np.cos(grade_rad) * rolling
        + 0.5 * air_density_kgpm3 * drag_area_m2 * speed_mps * speed_mps
        + weight * np.sin(grade_rad)
    )
