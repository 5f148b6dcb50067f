"""The plant's frames (plant_sim.frames): what the sensor frames carry, decoded with the project's
codec and with cantools, and what received TSC1 / XBR / TC1 frames mean to the plant."""

from __future__ import annotations

import math

import cantools
import numpy as np
import pytest

from controller.codec import Codec
from controller.layout import default_dbc_path
from controller.tp import BamReassembler
from plant_sim.cycles import load_cycle
from plant_sim.frames import (
    BURST_ORDER,
    REFERENCE_TORQUE_NM,
    TC1_DOWNSHIFT_1,
    TC1_HOLD,
    TC1_UPSHIFT_1,
    BrakeMode,
    SensorEncoder,
    TorqueMode,
    actuator_command,
    interpret_tc1,
    interpret_tsc1,
    interpret_xbr,
)
from plant_sim.road import GradeProfile
from plant_sim.vehicle import ActuatorCommand, GearRequest, SingleVehiclePlant


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec.load()


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(default_dbc_path()))


@pytest.fixture(scope="module")
def drive():
    """A baseline drive on hudds over a 2 % hill: (plant, list of outputs every period)."""
    grade = GradeProfile.from_percent(np.array([0.0, 200.0, 400.0]), np.array([0.0, 2.0, -1.0]))
    plant = SingleVehiclePlant(load_cycle("hudds"), grade=grade)
    outs = [plant.reset(0)]
    for _ in range(1500):
        outs.append(plant.step(ActuatorCommand()))
    return plant, outs


def _encode_all(enc: SensorEncoder, out, friction_nm: float) -> dict[str, bytes]:
    frames = {name: enc.encode(name, out) for name in BURST_ORDER if name in enc._encoders}
    frames["EEC1"] = enc.eec1(out, friction_nm)
    frames["EEC3"] = enc.eec3(enc.friction_pct_on_bus(out.nominal_friction_torque_nm))
    frames["EcoSwitches"] = enc.eco_switches(True)
    return frames


def test_sensor_frames_carry_the_plant_outputs(codec, db, drive):
    plant, outs = drive
    enc = SensorEncoder(codec, plant.model.engine_map)
    seen_shift = seen_grade = seen_brake = False
    for out in outs[::7]:
        fric_pct = enc.friction_pct_on_bus(out.nominal_friction_torque_nm)
        fric_nm = enc.friction_nm_of_pct(fric_pct)
        frames = _encode_all(enc, out, fric_nm)
        dec = {n: codec.decode(enc.frame_ids[n], data) for n, data in frames.items()}
        for name, data in frames.items():  # cantools agrees on every frame
            ct = db.decode_message(enc.frame_ids[name], data, decode_choices=False)
            for sig, value in dec[name].as_dict().items():
                if value is not None:
                    assert ct[sig] == pytest.approx(value, abs=1e-9), (name, sig)
        assert dec["CCVS1"]["WheelBasedVehicleSpeed"] == pytest.approx(
            out.wheel_speed_mps * 3.6, abs=0.5 / 256
        )
        assert dec["CCVS1"]["BrakeSwitch"] == (1 if out.brake_switch else 0)
        assert dec["EEC1"]["EngSpeed"] == pytest.approx(out.engine_speed_rpm, abs=0.0625)
        assert dec["EEC2"]["AccelPedalPos1"] == pytest.approx(out.accelerator_pedal_pct, abs=0.2)
        assert dec["EBC1"]["BrakePedalPos"] == pytest.approx(out.brake_pedal_pct, abs=0.2)
        assert dec["ACCS"]["LongitudinalAcceleration"] == pytest.approx(
            out.longitudinal_accel_mps2, abs=0.005
        )
        assert dec["SSI"]["PitchAngle"] == pytest.approx(math.degrees(out.grade_rad), abs=0.001)
        assert dec["LFE1"]["EngFuelRate"] == pytest.approx(out.fuel_rate_lph, abs=0.025)
        assert dec["ETC2"]["TransCurrentGear"] == out.current_gear
        assert dec["ETC2"]["TransSelectedGear"] == out.selected_gear
        assert dec["ETC1"]["TransShiftInProcess"] == (1 if out.shift_in_process else 0)
        assert dec["ETC1"]["TransOutputShaftSpeed"] == pytest.approx(
            out.output_shaft_speed_rpm, abs=0.0625
        )
        assert dec["EcoSwitches"]["EcoAssistEnableSwitch"] == 1
        if out.shift_in_process:  # neutral while shifting: no ratio
            seen_shift = True
            assert dec["ETC2"]["TransActualGearRatio"] is None
        else:
            assert dec["ETC2"]["TransActualGearRatio"] == pytest.approx(
                out.actual_gear_ratio, abs=0.0005
            )
        seen_grade |= abs(out.grade_rad) > 0.01
        seen_brake |= out.brake_switch
        # indicated torque: the EEC3 friction in effect recovers the net torque
        actual_pct = (
            dec["EEC1"]["ActualEngPercentTorque"] + dec["EEC1"]["ActualEngPercentTorqueFract"]
        )
        fric_bus = dec["EEC3"]["NominalFrictionPercentTorque"] * REFERENCE_TORQUE_NM / 100
        net = actual_pct * REFERENCE_TORQUE_NM / 100 - fric_bus
        assert net == pytest.approx(out.actual_engine_torque_nm, abs=0.0625 * 12 + 1e-9)
        assert dec["EEC1"]["SrcAddrssOfCtrllngDvcForEngCtrl"] == 0x00  # no override here
    assert seen_shift and seen_grade and seen_brake


def test_ec1_over_bam_carries_the_reference_torque(codec, db, drive):
    plant, _ = drive
    enc = SensorEncoder(codec, plant.model.engine_map)
    frames = enc.ec1_frames()
    assert len(frames) == 7  # TP_CM + 6 TP_DT for 40 bytes
    tp = BamReassembler()
    done = None
    for can_id, data in frames:
        done = tp.feed(can_id, data, 0.0) or done
    pgn, sa, payload = done
    assert (pgn, sa) == (0xFEE3, 0x00)
    d = codec.decode(codec["EC1"].frame_id, payload)
    assert d["EngReferenceTorque"] == REFERENCE_TORQUE_NM
    assert d["EngSpeedAtIdlePoint1"] == plant.model.engine_map.idle_speed_rpm
    assert db.decode_message(codec["EC1"].frame_id, payload)["EngReferenceTorque"] == 1200


def _tsc1(codec, **values):
    data = codec.encode("TSC1", values, counter=3)
    return codec.decode(codec["TSC1"].frame_id, data)


def test_tsc1_modes_and_indicated_torque_round_trip(codec, drive):
    plant, _ = drive
    enc = SensorEncoder(codec, plant.model.engine_map)
    assert interpret_tsc1(_tsc1(codec, EngOverrideCtrlMode=0)) == (TorqueMode.NO_OVERRIDE, None)
    assert interpret_tsc1(_tsc1(codec, EngOverrideCtrlMode=1, EngRqedSpeed_SpeedLimit=900.0)) == (
        TorqueMode.SPEED_CONTROL_UNSUPPORTED,
        None,
    )
    assert interpret_tsc1(_tsc1(codec, EngOverrideCtrlMode=2)) == (
        TorqueMode.TORQUE_NOT_AVAILABLE,
        None,
    )
    fric_nm = enc.friction_nm_of_pct(enc.friction_pct_on_bus(87.3))
    for net_wanted in (-80.0, 0.0, 123.4, 640.0, 1111.1):
        # what a controller sends: indicated % with the EEC3 friction it received, 0.125 % steps
        pct = math.floor((net_wanted + fric_nm) / REFERENCE_TORQUE_NM * 100 * 8) / 8
        whole = math.floor(pct)
        msg = _tsc1(
            codec,
            EngOverrideCtrlMode=2,
            EngRqedTorque_TorqueLimit=whole,
            EngRqedTorqueHighResolution=pct - whole,
        )
        mode, got = interpret_tsc1(msg)
        assert mode == TorqueMode.TORQUE_CONTROL and got == pytest.approx(pct)
        cmd = actuator_command(
            (mode, got), None, None, drivers_demand_nm=500.0, friction_nm_bus=fric_nm, encoder=enc
        )
        assert cmd.engine_torque_request_nm == pytest.approx(net_wanted, abs=1.5)
        assert cmd.brake_demand_mps2 is None and cmd.gear_request is GearRequest.NONE
    limit = interpret_tsc1(_tsc1(codec, EngOverrideCtrlMode=3, EngRqedTorque_TorqueLimit=30))
    assert limit == (TorqueMode.LIMIT, 30)
    for demand, expected in ((500.0, 0.3 * 1200 - fric_nm), (100.0, 100.0)):
        cmd = actuator_command(
            limit, None, None, drivers_demand_nm=demand, friction_nm_bus=fric_nm, encoder=enc
        )
        assert cmd.engine_torque_request_nm == pytest.approx(expected)


def test_xbr_and_tc1_meaning(codec, drive):
    plant, _ = drive
    enc = SensorEncoder(codec, plant.model.engine_map)

    def xbr(**values):
        return codec.decode(codec["XBR"].frame_id, codec.encode("XBR", values, counter=5))

    assert interpret_xbr(xbr(XBRCtrlMode=0, ExternalAccelerationDemand=-2.0)) == (
        BrakeMode.NO_OVERRIDE,
        None,
    )
    mode, accel = interpret_xbr(xbr(XBRCtrlMode=1, ExternalAccelerationDemand=-2.5))
    assert mode == BrakeMode.BRAKE and accel == pytest.approx(-2.5, abs=0.0005)
    assert interpret_xbr(xbr(XBRCtrlMode=2, ExternalAccelerationDemand=1.0)) == (
        BrakeMode.BRAKE,
        0.0,
    )  # XBR may ask for acceleration: not a brake demand
    assert interpret_xbr(xbr(XBRCtrlMode=1))[0] == BrakeMode.DEMAND_NOT_AVAILABLE
    assert interpret_xbr(xbr(XBRCtrlMode="NotDefined"))[0] == BrakeMode.NO_OVERRIDE

    def tc1(value):
        return interpret_tc1(
            codec.decode(codec["TC1"].frame_id, codec.encode("TC1", {"TransRequestedGear": value}))
        )

    choices = codec["TC1"].layout.signals[codec["TC1"].index["TransRequestedGear"]].choices
    name = {raw: str(n) for raw, n in choices.items()}
    assert tc1(name[TC1_UPSHIFT_1]) == ("up", GearRequest.UP)
    assert tc1(name[TC1_DOWNSHIFT_1]) == ("down", GearRequest.DOWN)
    assert tc1(name[TC1_HOLD]) == ("hold", GearRequest.HOLD)
    assert tc1(None) == ("no_action", GearRequest.NONE)
    assert tc1(5) == ("other", GearRequest.NONE)  # a specific gear: gearbox's own schedule
    assert tc1("Upshift2") == ("other", GearRequest.NONE)
    cmd = actuator_command(
        None,
        (BrakeMode.BRAKE, -1.2),
        ("up", GearRequest.UP),
        drivers_demand_nm=300.0,
        friction_nm_bus=60.0,
        encoder=enc,
    )
    assert cmd == ActuatorCommand(None, -1.2, GearRequest.UP)
