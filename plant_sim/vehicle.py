"""Single-vehicle plant driven by actuator-level commands: the physics behind the CAN node.

The plant CAN node (issue 9) decodes TSC1 / XBR / TC1 from the bus, calls
:meth:`SingleVehiclePlant.step` once per control period, and encodes the returned
:class:`PlantOutputs` into the sensor frames. No CAN here: only SI units and explicit "no
command" values, so the node is a thin shell and this class is testable without a bus.

Command semantics (what a J1939 engine, brake system and gearbox do):

* ``engine_torque_request_nm`` — TSC1 requested torque as *net* flywheel torque (N·m). ``None``
  means no override (TSC1 absent, stale or mode 00b): the engine follows the driver's demand,
  i.e. the plant's own baseline (A_des converted to torque, ``controller.baseline``).
* ``brake_demand_mps2`` — XBR external acceleration demand (m/s², <= 0), converted to
  service-brake wheel torque with the nominal mass (``controller.actuation``). ``None`` means
  no XBR: the service brakes follow the driver's brake pedal (the baseline's brake part).
* ``gear_request`` — TC1: ``DOWN`` / ``HOLD`` / ``UP`` one gear, or ``NONE`` ("take no
  action"): the gearbox runs its own schedule (the baseline's fuel-optimal shift).

The physics is the same compiled kernel as :class:`plant_sim.env.VecPlantEnv`
(:func:`plant_sim.dynamics.advance_vehicle`); a test steps both with the same commands and
compares the trajectories.

Torques in :class:`PlantOutputs` are net (brake) torques. J1939's EEC1 percentages are
indicated torques: the node adds ``nominal_friction_torque_nm`` before dividing by the
reference torque (EC1 SPN 544; the full-load maximum, 1200 N·m, is the natural choice).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from controller.actuation import wheel_torque_to_actuators, xbr_accel_to_brake_torque
from controller.baseline import BaselineController
from controller.engine_map import DIESEL_DENSITY_KG_PER_L, EngineMap
from controller.policy_api import VehicleSignals
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.driver import make_lead_knots
from plant_sim.dynamics import (
    CLUTCH_OPEN,
    CLUTCH_SLIPPING,
    STATE_DTYPE,
    actuator_kernel,
    reset_kernel,
)
from plant_sim.env import signals_from_state
from plant_sim.metrics import RunMetrics, metrics_from_state
from plant_sim.model import PlantModel
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile


class GearRequest(enum.IntEnum):
    """TC1 requested gear, reduced to what the policy can ask for."""

    DOWN = -1
    """Downshift one gear (TC1 SPN 525 = 0xF7)."""
    HOLD = 0
    """Hold the current gear (0xFD)."""
    UP = 1
    """Upshift one gear (0xF9)."""
    NONE = 2
    """Take no action (0xFF): the gearbox follows its own shift schedule."""


class CommandError(ValueError):
    """An actuator command is out of range or not a number."""


@dataclass(frozen=True)
class ActuatorCommand:
    """One control period's commands. ``None`` fields mean "no command" (see module doc)."""

    engine_torque_request_nm: float | None = None
    """TSC1 torque request, net flywheel torque (N·m); None = no override."""
    brake_demand_mps2: float | None = None
    """XBR external acceleration demand (m/s², <= 0); None = driver's brake pedal."""
    gear_request: GearRequest = GearRequest.NONE
    """TC1 shift request."""

    def __post_init__(self) -> None:
        for name in ("engine_torque_request_nm", "brake_demand_mps2"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise CommandError(f"{name} must be a finite number or None, got {value!r}")
        try:
            object.__setattr__(self, "gear_request", GearRequest(self.gear_request))
        except ValueError:
            raise CommandError(
                f"gear_request must be one of {[g.name for g in GearRequest]}, "
                f"got {self.gear_request!r}"
            ) from None


@dataclass(frozen=True)
class DriverDemand:
    """What the driver (through the plant's own baseline) asks for right now."""

    wheel_torque_nm: float
    """Baseline wheel torque for the current A_des."""
    engine_torque_nm: float
    """Its engine part: EEC1 driver's demand torque (net)."""
    brake_torque_nm: float
    """Its service-brake part (<= 0)."""
    gear_cmd: int
    """The gearbox's own shift decision (-1, 0, +1)."""


@dataclass(frozen=True)
class PlantOutputs:
    """Everything the plant broadcasts, after a step (or at reset), in SI units."""

    time_s: float
    """Simulated time since the start of the cycle."""
    engine_speed_rpm: float
    """EEC1 SPN 190."""
    actual_engine_torque_nm: float
    """EEC1 SPN 513 as net torque (last physics step)."""
    drivers_demand_engine_torque_nm: float
    """EEC1 SPN 512 as net torque: the driver's demand for the coming period."""
    nominal_friction_torque_nm: float
    """EEC3 SPN 514 as N·m (positive): -motoring torque at the current speed."""
    accelerator_pedal_pct: float
    """EEC2 SPN 91 (0.4 % steps)."""
    brake_pedal_pct: float
    """EBC1 SPN 521 (0.4 % steps)."""
    brake_switch: bool
    """CCVS1 SPN 597 / EBC1 SPN 1121: brake pedal pressed."""
    wheel_speed_mps: float
    """CCVS1 SPN 84 (m/s; x 3.6 for km/h)."""
    output_shaft_speed_rpm: float
    """ETC1 SPN 191."""
    input_shaft_speed_rpm: float
    """ETC1 SPN 161."""
    clutch_slip_pct: float
    """ETC1 SPN 522: (engine - input shaft) / engine while launching."""
    driveline_engaged: bool
    """ETC1 SPN 560: engine coupled to the wheels (closed or slipping clutch, no shift)."""
    shift_in_process: bool
    """ETC1 SPN 574."""
    current_gear: int
    """ETC2 SPN 523: engaged gear (the one being left during a shift)."""
    selected_gear: int
    """ETC2 SPN 524: target gear."""
    actual_gear_ratio: float
    """ETC2 SPN 526: gearbox ratio of the current gear; NaN while shifting (neutral)."""
    fuel_rate_gps: float
    """Mean fuel mass flow over the last period (g/s)."""
    fuel_rate_lph: float
    """LFE1 SPN 183 (L/h) at the diesel density of ``controller.engine_map``."""
    longitudinal_accel_mps2: float
    """ACCS SPN 5348: mean acceleration over the last period (A_e)."""
    grade_rad: float
    """Road grade at the vehicle (SSI pitch angle, rad)."""
    gap_m: float
    """Bumper-to-bumper gap to the lead vehicle."""
    lead_speed_mps: float
    """Lead vehicle speed."""
    accel_des_mps2: float
    """A_des as reconstructed from the pedals (what the controller should compute)."""
    brake_torque_nm: float
    """Service-brake wheel torque applied in the last period (<= 0)."""
    engine_torque_request_nm: float
    """Engine torque request applied in the last period (override or driver's demand)."""
    torque_overridden: bool
    """True if the last period's engine torque came from a TSC1 override."""
    brake_overridden: bool
    """True if the last period's brake came from XBR."""
    gear_requested: bool
    """True if the last period's shift decision came from TC1 (not the gearbox's own)."""
    shift_overridden: bool
    """True if the last period's shift request was infeasible and refused."""
    done: bool
    """True once the cycle is over."""
    collided: bool
    """True while the gap is <= 0."""


class SingleVehiclePlant:
    """One truck on one cycle, stepped one control period at a time by actuator commands."""

    def __init__(
        self,
        cycle: str | Cycle = "ftp_hudds",
        params: PlantParams | None = None,
        *,
        grade: GradeProfile | None = None,
        randomize_lead: bool = False,
        seed: int | None = None,
        engine_map: EngineMap | None = None,
        baseline: BaselineController | None = None,
    ) -> None:
        self.cycle = load_cycle(cycle) if isinstance(cycle, str) else cycle
        self.params = PlantParams() if params is None else params
        self.model = PlantModel.build(
            self.params,
            self.cycle,
            grade=grade,
            engine_map=engine_map,
            terminate_on_collision=False,
        )
        self.baseline = (
            BaselineController(spec=self.params.vehicle, engine_map=self.model.engine_map)
            if baseline is None
            else baseline
        )
        self.randomize_lead = bool(randomize_lead)
        self._rng = np.random.default_rng(seed)
        self._state = np.zeros(1, dtype=STATE_DTYPE)
        self._knots = make_lead_knots(None, 1, self.cycle.duration_s, self.params.lead)
        self._obs = np.zeros((1, 4))
        self._mask = np.zeros((1, 3), dtype=np.bool_)
        self._eng = np.zeros(1)
        self._brake = np.zeros(1)
        self._gear = np.zeros(1, dtype=np.int64)
        self._demand: DriverDemand | None = None
        self._last = (False, False, False)
        self._has_reset = False

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None) -> PlantOutputs:
        """Start the cycle again (both vehicles at rest); returns the first outputs."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self.randomize_lead:
            self._knots = make_lead_knots(self._rng, 1, self.cycle.duration_s, self.params.lead)
        reset_kernel(
            self._state,
            np.zeros(1, dtype=np.int64),
            self.model.record,
            self.model.tables,
            self._knots,
            self._obs,
            self._mask,
        )
        self._has_reset = True
        self._last = (False, False, False)
        self._demand = self._driver_demand()
        return self._outputs()

    def step(self, command: ActuatorCommand) -> PlantOutputs:
        """Advance one control period with ``command``; returns the new outputs."""
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        if not isinstance(command, ActuatorCommand):
            raise CommandError(f"expected an ActuatorCommand, got {type(command).__name__}")
        demand = self._demand
        assert demand is not None
        torque_override = command.engine_torque_request_nm is not None
        brake_override = command.brake_demand_mps2 is not None
        gear_requested = command.gear_request is not GearRequest.NONE
        self._eng[0] = (
            command.engine_torque_request_nm if torque_override else demand.engine_torque_nm
        )
        if brake_override:
            self._brake[0] = xbr_accel_to_brake_torque(
                float(command.brake_demand_mps2),
                self.params.vehicle.mass_kg,
                self.params.vehicle.wheel_radius_m,
            )
        else:
            self._brake[0] = demand.brake_torque_nm
        self._gear[0] = int(command.gear_request) if gear_requested else demand.gear_cmd
        actuator_kernel(
            self._state,
            self._eng,
            self._brake,
            self._gear,
            self.model.record,
            self.model.tables,
            self._knots,
        )
        self._last = (torque_override, brake_override, gear_requested)
        self._demand = self._driver_demand()
        return self._outputs()

    @property
    def done(self) -> bool:
        """True once the cycle's duration has been simulated."""
        return bool(self._state[0]["time_s"] >= self.cycle.duration_s - 1e-9)

    @property
    def state(self) -> np.ndarray:
        """Read-only view of the one-row state (:data:`plant_sim.dynamics.STATE_DTYPE`)."""
        view = self._state.view()
        view.flags.writeable = False
        return view

    @property
    def driver_demand(self) -> DriverDemand:
        """The baseline's commands for the coming period (what "no override" applies)."""
        if self._demand is None:
            raise RuntimeError("call reset() first")
        return self._demand

    def observation(self) -> tuple[np.ndarray, np.ndarray, VehicleSignals]:
        """(obs [1, 4], gear_mask [1, 3], signals) as a policy would see them."""
        return self._obs.copy(), self._mask.copy(), self._signals()

    def metrics(self) -> RunMetrics:
        """Metrics of the run so far."""
        return metrics_from_state(self._state[0])

    # -------------------------------------------------------------- helpers
    def _signals(self) -> VehicleSignals:
        return signals_from_state(self._state)

    def _driver_demand(self) -> DriverDemand:
        self._write_observation()
        signals = self._signals()
        wheel, gear_cmd = self.baseline.act(self._obs, self._mask, signals)
        st = self._state
        split = wheel_torque_to_actuators(
            wheel,
            st["speed_mps"],
            st["gear"],
            signals.clutch_engaged,
            self.params.vehicle,
            self.model.engine_map,
        )
        brake = xbr_accel_to_brake_torque(
            split.xbr_accel_mps2, self.params.vehicle.mass_kg, self.params.vehicle.wheel_radius_m
        )
        return DriverDemand(
            wheel_torque_nm=float(wheel[0]),
            engine_torque_nm=float(split.engine_torque_nm[0]),
            brake_torque_nm=float(brake[0]),
            gear_cmd=int(gear_cmd[0]),
        )

    def _write_observation(self) -> None:
        # The kernels write obs/mask on reset and in the env; recompute here from the state.
        st = self._state[0]
        self._obs[0] = (st["speed_mps"], st["accel_mps2"], st["accel_des_mps2"], st["target_gear"])
        dt = self.params.vehicle.drivetrain
        self._mask[:] = dt.feasible_shift_mask(
            np.array([st["speed_mps"]]), np.array([st["gear"]]), np.array([st["shift_lock_s"] > 0])
        )

    def _outputs(self) -> PlantOutputs:
        st = self._state[0]
        emap = self.model.engine_map
        dt = self.params.vehicle.drivetrain
        clutch = int(st["clutch_state"])
        speed = float(st["speed_mps"])
        engine_speed = float(st["engine_speed_rpm"])
        gear = int(st["gear"])
        output_shaft = float(dt.output_shaft_speed_rpm(speed))
        shifting = clutch == CLUTCH_OPEN
        if shifting:
            input_shaft = engine_speed
        else:
            input_shaft = output_shaft * dt.gear_ratios[gear - 1]
        slip = (
            100.0 * (engine_speed - input_shaft) / engine_speed
            if clutch == CLUTCH_SLIPPING and engine_speed > 0
            else 0.0
        )
        demand = self._demand
        assert demand is not None
        torque_override, brake_override, gear_requested = self._last
        fuel_gps = float(st["fuel_rate_gps"])
        return PlantOutputs(
            time_s=float(st["time_s"]),
            engine_speed_rpm=engine_speed,
            actual_engine_torque_nm=float(st["engine_torque_nm"]),
            drivers_demand_engine_torque_nm=demand.engine_torque_nm,
            nominal_friction_torque_nm=float(-emap.motoring_torque_nm(engine_speed)),
            accelerator_pedal_pct=float(st["accel_pedal_pct"]),
            brake_pedal_pct=float(st["brake_pedal_pct"]),
            brake_switch=bool(st["brake_pedal_pct"] > 0.0),
            wheel_speed_mps=speed,
            output_shaft_speed_rpm=output_shaft,
            input_shaft_speed_rpm=float(input_shaft),
            clutch_slip_pct=float(slip),
            driveline_engaged=not shifting,
            shift_in_process=shifting,
            current_gear=gear,
            selected_gear=int(st["target_gear"]),
            actual_gear_ratio=math.nan if shifting else float(dt.gear_ratios[gear - 1]),
            fuel_rate_gps=fuel_gps,
            fuel_rate_lph=fuel_gps * 3.6 / DIESEL_DENSITY_KG_PER_L,
            longitudinal_accel_mps2=float(st["accel_mps2"]),
            grade_rad=float(st["grade_rad"]),
            gap_m=float(st["gap_m"]),
            lead_speed_mps=float(st["lead_speed_mps"]),
            accel_des_mps2=float(st["accel_des_mps2"]),
            brake_torque_nm=float(st["brake_torque_nm"]),
            engine_torque_request_nm=float(st["engine_request_nm"]),
            torque_overridden=torque_override,
            brake_overridden=brake_override,
            gear_requested=gear_requested,
            shift_overridden=bool(st["shift_overridden"]),
            done=self.done,
            collided=bool(st["collided"]),
        )
