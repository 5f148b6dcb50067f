"""Run the controller's decision chain against the simulated truck in one process.

``ecoshift evaluate --controller P.onnx`` uses this: the same
:class:`controller.pipeline.ControlPipeline` (policy → actuation split → safety supervisor)
that the CAN controller runs, fed with the plant's outputs instead of decoded frames, with its
commands applied as TSC1/XBR/TC1 would be (``docs/closed_loop.md``). Only the transport and
the frame quantisation differ from a run over the bus, which makes the two comparable within 1 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller import supervisor as sv
from controller.pipeline import ControlPipeline, Readings
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.metrics import RunMetrics
from plant_sim.vehicle import ActuatorCommand, GearRequest, PlantOutputs, SingleVehiclePlant

REFERENCE_TORQUE_NM = 1200.0
ECO_ENABLE_AT_S = 1.5

_GEAR = {
    sv.GearRequest.UPSHIFT_1: GearRequest.UP,
    sv.GearRequest.DOWNSHIFT_1: GearRequest.DOWN,
    sv.GearRequest.HOLD: GearRequest.HOLD,
    sv.GearRequest.TAKE_NO_ACTION: GearRequest.NONE,
}


def _r(value: float, age_s: float = 0.0) -> sv.Reading:
    if value is None or not math.isfinite(value):
        return sv.Reading(math.nan, age_s, sv.SignalStatus.NOT_AVAILABLE)
    return sv.Reading(float(value), age_s)


def readings_from_outputs(
    out: PlantOutputs,
    reference_torque_nm: float = REFERENCE_TORQUE_NM,
    eco_at_s: float = ECO_ENABLE_AT_S,
) -> Readings:
    """What the controller would decode from the plant's frames for these outputs."""
    ref = reference_torque_nm
    fric = out.nominal_friction_torque_nm
    return Readings(
        now_s=out.time_s,
        vehicle_speed_kph=_r(out.wheel_speed_mps * 3.6),
        accel_mps2=_r(out.longitudinal_accel_mps2),
        accel_pedal_pct=_r(out.accelerator_pedal_pct),
        brake_pedal_pct=_r(out.brake_pedal_pct),
        brake_switch=_r(1.0 if out.brake_switch else 0.0),
        engine_speed_rpm=_r(out.engine_speed_rpm),
        driver_demand_pct=_r(100.0 * (out.drivers_demand_engine_torque_nm + fric) / ref),
        actual_torque_pct=_r(100.0 * (out.actual_engine_torque_nm + fric) / ref),
        friction_pct=_r(100.0 * fric / ref),
        current_gear=_r(out.current_gear),
        selected_gear=_r(out.selected_gear),
        shift_in_process=_r(1.0 if out.shift_in_process else 0.0),
        output_shaft_speed_rpm=_r(out.output_shaft_speed_rpm),
        driveline_engaged=_r(1.0 if out.driveline_engaged else 0.0),
        clutch_slip_pct=_r(out.clutch_slip_pct),
        grade_rad=_r(out.grade_rad),
        reference_torque_nm=ref,
        eco_enable=out.time_s >= eco_at_s,
    )


def actuator_command(
    cmd: sv.Command, friction_nm: float, reference_torque_nm: float = REFERENCE_TORQUE_NM
) -> ActuatorCommand:
    """The plant-side meaning of a supervisor command (TSC1 indicated %, XBR, TC1)."""
    engine = None
    if cmd.override_mode is sv.OverrideMode.TORQUE_CONTROL and cmd.engine_torque_pct is not None:
        engine = cmd.engine_torque_pct / 100.0 * reference_torque_nm - friction_nm
    brake = None if cmd.brake_accel_mps2 is None else min(0.0, cmd.brake_accel_mps2)
    return ActuatorCommand(engine, brake, _GEAR[cmd.gear_request])


@dataclass
class PipelineRun:
    metrics: RunMetrics
    modes: dict[str, int]
    trace: dict[str, np.ndarray]


def run_pipeline(
    pipeline: ControlPipeline, cycle: str | Cycle, seed: int | None = None
) -> PipelineRun:
    """Drive one cycle with the pipeline in control; returns metrics, mode counts and a trace."""
    cyc = load_cycle(cycle) if isinstance(cycle, str) else cycle
    plant = SingleVehiclePlant(cyc, seed=seed)
    out = plant.reset()
    modes: dict[str, int] = {}
    keys = (
        "time_s",
        "speed_mps",
        "accel_des_mps2",
        "accel_mps2",
        "gear",
        "engine_speed_rpm",
        "engine_torque_nm",
        "wheel_torque_nm",
        "fuel_rate_gps",
    )
    trace: dict[str, list] = {k: [] for k in keys}
    while not plant.done:
        res = pipeline.cycle(readings_from_outputs(out))
        modes[res.command.mode.name] = modes.get(res.command.mode.name, 0) + 1
        out = plant.step(actuator_command(res.command, out.nominal_friction_torque_nm))
        trace["time_s"].append(out.time_s)
        trace["speed_mps"].append(out.wheel_speed_mps)
        trace["accel_des_mps2"].append(out.accel_des_mps2)
        trace["accel_mps2"].append(out.longitudinal_accel_mps2)
        trace["gear"].append(out.current_gear)
        trace["engine_speed_rpm"].append(out.engine_speed_rpm)
        trace["engine_torque_nm"].append(out.actual_engine_torque_nm)
        trace["wheel_torque_nm"].append(
            float("nan") if res.action is None else float(res.action.wheel_torque_nm[0])
        )
        trace["fuel_rate_gps"].append(out.fuel_rate_gps)
    return PipelineRun(plant.metrics(), modes, {k: np.asarray(v) for k, v in trace.items()})
