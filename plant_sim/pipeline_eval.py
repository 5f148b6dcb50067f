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
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile
from plant_sim.schedule import EC1_PERIOD_S, EEC3_PERIOD_S, Schedule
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


class CodecLink:
    """The bus without the transport: the plant node's frames, encoded and decoded.

    Each period the plant's outputs become the sensor burst of ``docs/closed_loop.md`` (the
    node's own :class:`plant_sim.frames.SensorEncoder`, EEC3 every 250 ms and EC1 every 5 s of
    sim time, on the node's own schedule, :mod:`plant_sim.schedule`), the controller decodes
    them with its own :class:`controller.run.BusInputs`, and its command frames
    (``controller.run.CommandEncoder``) are decoded and applied as the node applies them. So a
    policy sees exactly the quantised values it sees on the bus.
    """

    def __init__(self, eco_at_s: float = ECO_ENABLE_AT_S):
        from controller.codec import Codec
        from controller.engine_map import load_engine_map
        from controller.run import BusInputs, CommandEncoder
        from plant_sim.frames import SensorEncoder

        self.codec = Codec.load()
        self.plant_codec = Codec.load()
        self.enc = SensorEncoder(self.plant_codec, load_engine_map())
        self.inputs = BusInputs(self.codec)
        self.commands = CommandEncoder(self.plant_codec, 0)
        self.eco_at_s = eco_at_s
        self._eec3 = Schedule(EEC3_PERIOD_S)
        self._ec1 = Schedule(EC1_PERIOD_S)
        self.friction_nm = 0.0
        self._friction_pct = 0

    def _ingest(self, can_id: int, data: bytes, stamp_s: float) -> None:
        import can

        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=True)
        self.inputs.ingest(msg, stamp_s)

    def readings(self, out: PlantOutputs, now_s: float) -> Readings:
        from plant_sim.frames import BURST_ORDER

        enc, ids, stamp = self.enc, self.plant_codec, now_s
        for name in BURST_ORDER:
            if name == "EEC3":
                if not self._eec3.due(out.time_s):
                    continue
                self._friction_pct = enc.friction_pct_on_bus(out.nominal_friction_torque_nm)
                self.friction_nm = enc.friction_nm_of_pct(self._friction_pct)
                data = enc.eec3(self._friction_pct)
            elif name == "EC1":
                if self._ec1.due(out.time_s):
                    for can_id, frame in enc.ec1_frames():
                        self._ingest(can_id, frame, stamp)
                continue
            elif name == "EEC1":
                data = enc.eec1(out, self.friction_nm)
            elif name == "EcoSwitches":
                data = enc.eco_switches(out.time_s + 1e-9 >= self.eco_at_s)
            else:
                data = enc.encode(name, out)
            self._ingest(ids[name].frame_id, data, stamp)
        return self.inputs.readings(now_s)

    def command(self, cmd: sv.Command, out: PlantOutputs) -> ActuatorCommand:
        from plant_sim.frames import actuator_command as node_command
        from plant_sim.frames import interpret_tc1, interpret_tsc1, interpret_xbr

        c = self.plant_codec
        frames = (self.commands.tsc1(cmd), self.commands.xbr(cmd), self.commands.tc1(cmd))
        d = {m.name: m for m in (c.decode(i, data) for i, data in frames)}
        tsc1 = interpret_tsc1(d["TSC1"])
        xbr = interpret_xbr(d["XBR"])
        return node_command(
            tsc1 if tsc1[1] is not None else None,
            xbr if xbr[1] is not None else None,
            interpret_tc1(d["TC1"]),
            drivers_demand_nm=out.drivers_demand_engine_torque_nm,
            friction_nm_bus=self.friction_nm,
            encoder=self.enc,
        )


def run_pipeline(
    pipeline: ControlPipeline,
    cycle: str | Cycle,
    seed: int | None = None,
    through_codec: bool = True,
    *,
    params: PlantParams | None = None,
    grade: GradeProfile | None = None,
) -> PipelineRun:
    """Drive one cycle with the pipeline in control; returns metrics, mode counts and a trace.

    ``params`` / ``grade``: the plant's parameters (e.g. another mass) and road; the pipeline
    keeps the nominal spec it was built with, as a controller on a real truck does.

    ``through_codec`` (default) passes every value through the frames as on the bus
    (:class:`CodecLink`); ``False`` hands the controller the plant's exact values.
    """
    cyc = load_cycle(cycle) if isinstance(cycle, str) else cycle
    plant = SingleVehiclePlant(cyc, params, grade=grade, seed=seed)
    out = plant.reset()
    link = CodecLink() if through_codec else None
    n_cycle = 0
    modes: dict[str, int] = {}
    keys = (
        "time_s",
        "speed_mps",
        "accel_des_mps2",
        "accel_mps2",
        "gear",
        "selected_gear",
        "engine_speed_rpm",
        "engine_torque_nm",
        "wheel_torque_cmd_nm",
        "brake_torque_nm",
        "fuel_rate_gps",
        "lead_speed_mps",
    )
    trace: dict[str, list] = {k: [] for k in keys}
    while not plant.done:
        if link is None:
            res = pipeline.cycle(readings_from_outputs(out))
            command = actuator_command(res.command, out.nominal_friction_torque_nm)
        else:
            # the controller's clock: one control period per trigger, as in controller/run.py
            n_cycle += 1
            res = pipeline.cycle(link.readings(out, n_cycle * pipeline.limits.control_period_s))
            command = link.command(res.command, out)
        modes[res.command.mode.name] = modes.get(res.command.mode.name, 0) + 1
        out = plant.step(command)
        trace["time_s"].append(out.time_s)
        trace["speed_mps"].append(out.wheel_speed_mps)
        trace["accel_des_mps2"].append(out.accel_des_mps2)
        trace["accel_mps2"].append(out.longitudinal_accel_mps2)
        trace["gear"].append(out.current_gear)
        trace["selected_gear"].append(out.selected_gear)
        trace["engine_speed_rpm"].append(out.engine_speed_rpm)
        trace["engine_torque_nm"].append(out.actual_engine_torque_nm)
        trace["wheel_torque_cmd_nm"].append(
            float("nan") if res.action is None else float(res.action.wheel_torque_nm[0])
        )
        trace["brake_torque_nm"].append(out.brake_torque_nm)
        trace["fuel_rate_gps"].append(out.fuel_rate_gps)
        trace["lead_speed_mps"].append(out.lead_speed_mps)
    return PipelineRun(plant.metrics(), modes, {k: np.asarray(v) for k, v in trace.items()})
