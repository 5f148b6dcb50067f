"""Plant configuration: frozen dataclasses with the paper's values as documented defaults.

The vehicle itself (:class:`controller.vehicle_spec.VehicleSpec`) lives in ``controller`` because
the controller's baseline needs the same numbers; the plant adds what only the world knows: the
driver, the traffic, the brake system's capability, the shift timing and the clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from controller.pedals import PedalMap
from controller.vehicle_spec import VehicleSpec


class ParamsError(ValueError):
    """A plant parameter is invalid (the message names it and its value)."""


def _positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ParamsError(f"{type(obj).__name__}.{name} must be > 0, got {value!r}")


@dataclass(frozen=True)
class DriverParams:
    """Intelligent Driver Model (Treiber et al. 2000) of the human driver, eq. (9)."""

    max_accel_mps2: float = 2.0
    """A_max (paper Table 1)."""
    comfortable_decel_mps2: float = 3.0
    """b, the comfortable deceleration (paper Table 1)."""
    accel_exponent: float = 4.0
    """delta (paper Table 1)."""
    time_headway_s: float = 3.0
    """Desired time headway t_h (paper Table 1)."""
    min_gap_m: float = 2.0
    """Jam distance s0: the bumper-to-bumper gap kept at standstill (Treiber's value)."""
    desired_speed_mps: float = 30.0
    """V_e,des, the free-road desired speed: 108 km/h (67 mph), a typical US truck speed
    governor setting and above every FTP/HUDDS speed, so on those cycles the lead sets the
    pace. On WLTC3 (131 km/h) and Artemis Road (111 km/h) the truck stays below the lead."""

    def __post_init__(self) -> None:
        _positive(
            self,
            "max_accel_mps2",
            "comfortable_decel_mps2",
            "accel_exponent",
            "time_headway_s",
            "min_gap_m",
            "desired_speed_mps",
        )


@dataclass(frozen=True)
class LeadRandomization:
    """Training traffic: the lead vehicle's speed trace is scaled by a random factor.

    The factor is piecewise linear in time with knots every ``interval_s`` (paper: "a
    randomization is added to the leading vehicle's velocity profile every 60 seconds"); each knot
    is drawn uniformly from [1 - amplitude, 1 + amplitude]. Scaling keeps the cycle's stops and
    the interpolation keeps the lead's speed continuous (no infinite acceleration at a knot).
    """

    interval_s: float = 60.0
    """Time between knots."""
    amplitude: float = 0.1
    """Half-width of the relative speed scale."""

    def __post_init__(self) -> None:
        _positive(self, "interval_s")
        if not (0.0 <= self.amplitude < 1.0):
            raise ParamsError(
                f"LeadRandomization.amplitude must be in [0, 1), got {self.amplitude!r}"
            )


@dataclass(frozen=True)
class PlantParams:
    """Everything the simulated world needs besides the cycle and the grade profile."""

    vehicle: VehicleSpec = field(default_factory=VehicleSpec)
    """The truck (paper Table 1; shared with the controller's nominal spec)."""
    driver: DriverParams = field(default_factory=DriverParams)
    """IDM driver."""
    pedals: PedalMap = field(default_factory=PedalMap)
    """How the driver's A_des becomes pedal positions (shared with the controller)."""
    lead: LeadRandomization = field(default_factory=LeadRandomization)
    """Lead-speed randomisation used when an environment is created with ``randomize_lead``."""
    control_period_s: float = 0.1
    """Control period (10 Hz): one env step, one policy decision. Part of a policy's metadata."""
    physics_dt_s: float = 0.01
    """Physics integration step; the control period must be a whole multiple of it."""
    shift_duration_s: float = 0.5
    """Torque interruption of one gear change (clutch open, engine synchronising). A typical
    AMT shift on a 10-speed range/splitter gearbox is 0.3-0.8 s; VECTO assumes 1 s for AMTs."""
    min_shift_interval_s: float = 1.0
    """Time after a shift ends before the gearbox accepts the next one (TCM dwell). Requests in
    between are overridden and counted, like any infeasible request."""
    service_brake_max_decel_mps2: float = 8.0
    """Capacity of the service brakes as a deceleration of the unladen nominal vehicle
    (0.8 g, a dry-road friction limit): max brake torque = m * a * r_w."""
    initial_gap_m: float = 2.0
    """Bumper-to-bumper gap to the lead at the start, both at rest (default: the jam gap)."""
    driver_brake_authority: bool = True
    """Env only (wheel-torque actions): apply the controller supervisor's brake rules to the
    policy's split, as on the bus — the driver's pedal brakes whenever it is pressed (the policy
    may then only lower the engine torque), and the policy may not brake while the accelerator
    is pressed. False gives the policy's wheel torque full braking authority (the paper's
    simulation). See ``plant_sim.dynamics.apply_brake_authority``."""

    def __post_init__(self) -> None:
        _positive(
            self,
            "control_period_s",
            "physics_dt_s",
            "shift_duration_s",
            "service_brake_max_decel_mps2",
            "initial_gap_m",
        )
        if self.physics_dt_s > 0.01 + 1e-12:
            raise ParamsError(f"physics_dt_s must be <= 0.01 s, got {self.physics_dt_s!r}")
        ratio = self.control_period_s / self.physics_dt_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ParamsError(
                f"control_period_s ({self.control_period_s!r}) must be a whole multiple of "
                f"physics_dt_s ({self.physics_dt_s!r})"
            )
        if self.shift_duration_s < self.physics_dt_s:
            raise ParamsError(
                f"shift_duration_s ({self.shift_duration_s!r}) must be at least one physics step"
            )

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(self.control_period_s / self.physics_dt_s)

    @property
    def max_brake_torque_nm(self) -> float:
        """Largest service-brake wheel torque magnitude (N·m)."""
        v = self.vehicle
        return v.mass_kg * self.service_brake_max_decel_mps2 * v.wheel_radius_m
