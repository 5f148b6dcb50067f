"""The plant's side of the DBC: :class:`PlantOutputs` → sensor frames, received commands → meaning.

Pure functions and one small encoder class, no bus and no clock, so the CAN node
(:mod:`plant_sim.can_node`) is a thin shell and every conversion here is testable on its own.
The contract is ``docs/closed_loop.md``; the conventions that matter to a receiver:

* **Torques are indicated** % of the reference torque :data:`REFERENCE_TORQUE_NM` (EC1 SPN 544,
  the engine's full-load maximum): indicated = net + nominal friction. The friction used is the
  value *in effect on the bus*, i.e. the one the last EEC3 carried (1 % steps), for both
  directions: EEC1 percentages are ``(net + F_bus) / T_ref`` and a TSC1 request ``p`` means the
  net torque ``p / 100 × T_ref − F_bus``. A controller that converts with the EEC3 it received
  therefore gets exactly the net torque it asked for (to TSC1's 0.125 % resolution), however
  coarse EEC3 is.
* **Not available** is sent where the plant does not model a signal (``None`` → all ones);
  J1939 status bits the plant does know (ABS inactive, cruise control off) are sent as such.
* **SSI pitch angle** = road grade, positive uphill (front higher than rear), in degrees.
* **ACCS longitudinal acceleration** = A_e, the mean acceleration over the last period (the
  kinematic acceleration, not an accelerometer's specific force).
* ``SrcAddrssOfCtrllngDvc...`` fields name who controlled the unit in the last period: the
  controller (0x27) when its command was applied, else the unit itself.
"""

from __future__ import annotations

import math

import numpy as np

from controller import j1939
from controller.codec import Codec, Decoded
from controller.engine_map import EngineMap
from controller.tp import bam_frames
from plant_sim.vehicle import ActuatorCommand, GearRequest, PlantOutputs

#: EC1 SPN 544: the torque every % torque on the bus refers to (the VECTO engine's full-load
#: maximum, so 100 % net is its peak torque).
REFERENCE_TORQUE_NM = 1200.0
#: The ECUs the plant plays, by source address.
PLANT_ADDRESSES = frozenset({j1939.SA_ENGINE, j1939.SA_TRANSMISSION, j1939.SA_BRAKES, j1939.SA_CAB})
CONTROLLER_ADDRESS = j1939.SA_CONTROLLER
#: Messages the controller sends that the plant acts on or counts.
COMMAND_MESSAGES = ("TSC1", "XBR", "TC1")
CONTROLLER_MESSAGES = ("TSC1", "XBR", "TC1", "EcoStatus", "EcoBhvTorque", "EcoBhvGear")
#: The lockstep sensor burst, in sending order; CCVS1 (the controller's trigger) is last.
#: EC1 stands for its BAM transfer (TP_CM + TP_DT frames).
BURST_ORDER = (
    "ETC2",
    "EBC1",
    "LFE1",
    "SSI",
    "EEC2",
    "EEC3",
    "EcoSwitches",
    "ACCS",
    "ETC1",
    "EEC1",
    "EC1",
    "CCVS1",
)
TRIGGER_MESSAGE = "CCVS1"
#: Messages that are not sent every control period in lockstep (sim-time schedules).
SCHEDULED_MESSAGES = ("EEC3", "EC1")

#: TC1 SPN 525 raw values the gearbox acts on (docs/can.md).
TC1_UPSHIFT_1 = 0xF9
TC1_DOWNSHIFT_1 = 0xF7
TC1_HOLD = 0xFD
_TC1_OFFSET = 125  # TransRequestedGear = raw - 125


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class SensorEncoder:
    """Encode one message of the sensor burst from the plant's outputs.

    Each message keeps a template of its signal values in DBC order (``None`` = not available)
    and fills the modelled signals, so the codec's sequence path is used. Values are clipped to
    the DBC range, as an ECU saturates a signal rather than refusing to send it.
    """

    def __init__(
        self,
        codec: Codec,
        engine_map: EngineMap,
        reference_torque_nm: float = REFERENCE_TORQUE_NM,
    ) -> None:
        if not (math.isfinite(reference_torque_nm) and reference_torque_nm > 0):
            raise ValueError(f"reference_torque_nm must be > 0, got {reference_torque_nm!r}")
        self.codec = codec
        self.engine_map = engine_map
        self.reference_torque_nm = float(reference_torque_nm)
        self._pct_per_nm = 100.0 / self.reference_torque_nm
        self.frame_ids = {name: codec[name].frame_id for name in codec.messages}
        self._templates = {name: [None] * len(codec[name].layout.signals) for name in BURST_ORDER}
        self._idx = {name: codec[name].index for name in BURST_ORDER}
        self._curve_rpm = np.asarray(engine_map.curve_speed_rpm, np.float64)
        self._full_load_nm = np.asarray(engine_map.full_load_torque_curve_nm, np.float64)
        self._ec1_frames = self._build_ec1()
        self._encoders = {
            "ETC2": self._etc2,
            "EBC1": self._ebc1,
            "LFE1": self._lfe1,
            "SSI": self._ssi,
            "EEC2": self._eec2,
            "ACCS": self._accs,
            "ETC1": self._etc1,
            "CCVS1": self._ccvs1,
        }

    # ---------------------------------------------------------------- conversions
    def friction_pct_on_bus(self, friction_nm: float) -> int:
        """The EEC3 SPN 514 value (whole %) that carries ``friction_nm``."""
        return int(_clip(round(friction_nm * self._pct_per_nm), 0, 125))

    def friction_nm_of_pct(self, friction_pct: float) -> float:
        """Friction torque (N·m) that an EEC3 percentage stands for."""
        return friction_pct * self.reference_torque_nm / 100.0

    def indicated_pct(self, net_nm: float, friction_nm: float) -> float:
        """Indicated % of the reference torque for a net torque."""
        return (net_nm + friction_nm) * self._pct_per_nm

    def net_torque_nm(self, indicated_pct: float, friction_nm: float) -> float:
        """Net torque (N·m) of an indicated % request (the TSC1 direction)."""
        return indicated_pct * self.reference_torque_nm / 100.0 - friction_nm

    # ---------------------------------------------------------------- frames
    def encode(self, name: str, out: PlantOutputs) -> bytes:
        """Frame data of a message that depends only on the outputs (not EEC1/EEC3/switches)."""
        return self._encoders[name](out)

    def eec1(self, out: PlantOutputs, friction_nm_bus: float) -> bytes:
        """EEC1: engine speed, actual / driver's demand / engine demand torque (indicated %)."""
        v = self._templates["EEC1"].copy()
        ix = self._idx["EEC1"]
        actual = _clip(
            self.indicated_pct(out.actual_engine_torque_nm, friction_nm_bus), -125, 125.875
        )
        actual_q = math.floor(actual * 8.0 + 0.5) / 8.0
        whole = math.floor(actual_q)
        if whole > 125:
            whole, actual_q = 125, 125.875
        v[ix["ActualEngPercentTorque"]] = whole
        v[ix["ActualEngPercentTorqueFract"]] = actual_q - whole
        v[ix["DriversDemandEngPercentTorque"]] = _clip(
            self.indicated_pct(out.drivers_demand_engine_torque_nm, friction_nm_bus), -125, 125
        )
        v[ix["EngDemandPercentTorque"]] = _clip(
            self.indicated_pct(out.engine_torque_request_nm, friction_nm_bus), -125, 125
        )
        v[ix["EngSpeed"]] = _clip(out.engine_speed_rpm, 0.0, 8031.875)
        # SPN 899: 8 (torque limiting) when a TSC1 shaped the last period's torque, else the
        # accelerator pedal (1) or no request (0).
        engine_overridden = out.torque_overridden
        if engine_overridden:
            mode = 8
        else:
            mode = 1 if out.accelerator_pedal_pct > 0 else 0
        v[ix["EngTorqueMode"]] = mode
        v[ix["SrcAddrssOfCtrllngDvcForEngCtrl"]] = (
            CONTROLLER_ADDRESS if engine_overridden else j1939.SA_ENGINE
        )
        v[ix["EngStarterMode"]] = 0  # SPN 1675: start not requested
        return self.codec.encode("EEC1", v)

    def eec3(self, friction_pct: int) -> bytes:
        """EEC3: nominal friction torque (whole % of the reference torque)."""
        v = self._templates["EEC3"].copy()
        v[self._idx["EEC3"]["NominalFrictionPercentTorque"]] = friction_pct
        return self.codec.encode("EEC3", v)

    def eco_switches(self, enabled: bool) -> bytes:
        """EcoSwitches: the driver's eco-assist enable switch (On = 1, Off = 0)."""
        return self.codec.encode("EcoSwitches", [1 if enabled else 0])

    def ec1_frames(self) -> list[tuple[int, bytes]]:
        """EC1 as its BAM transfer: TP_CM then TP_DT frames (constant for the run)."""
        return self._ec1_frames

    def _build_ec1(self) -> list[tuple[int, bytes]]:
        em = self.engine_map
        idle = float(em.idle_speed_rpm)
        fric = -float(em.motoring_torque_nm(idle))
        points = [idle, 1200.0, 1600.0, 2000.0, 2400.0]  # idle, peak-torque plateau, droop
        values: dict[str, float | None] = {"EngReferenceTorque": self.reference_torque_nm}
        names = [
            ("EngSpeedAtIdlePoint1", "EngPercentTorqueAtIdlePoint1"),
            ("EngSpeedAtPoint2", "EngPercentTorqueAtPoint2"),
            ("EngSpeedAtPoint3", "EngPercentTorqueAtPoint3"),
            ("EngSpeedAtPoint4", "EngPercentTorqueAtPoint4"),
            ("EngSpeedAtPoint5", "EngPercentTorqueAtPoint5"),
        ]
        for rpm, (speed_name, pct_name) in zip(points, names):
            fric = -float(em.motoring_torque_nm(rpm))
            values[speed_name] = rpm
            values[pct_name] = round(
                _clip(self.indicated_pct(float(em.full_load_torque_nm(rpm)), fric), 0, 250)
            )
        values["EngSpeedAtHighIdlePoint6"] = float(em.max_curve_speed_rpm)
        payload = self.codec.encode("EC1", values)
        return bam_frames(j1939.pgn_of(self.frame_ids["EC1"]), payload, j1939.SA_ENGINE)

    def _full_load_nm_at(self, rpm: float) -> float:
        if rpm > self._curve_rpm[-1]:
            return 0.0
        return float(np.interp(rpm, self._curve_rpm, self._full_load_nm))

    def _etc2(self, out: PlantOutputs) -> bytes:
        v = self._templates["ETC2"].copy()
        ix = self._idx["ETC2"]
        v[ix["TransSelectedGear"]] = out.selected_gear
        v[ix["TransCurrentGear"]] = out.current_gear
        ratio = out.actual_gear_ratio
        v[ix["TransActualGearRatio"]] = None if math.isnan(ratio) else _clip(ratio, 0.0, 64.255)
        return self.codec.encode("ETC2", v)

    def _ebc1(self, out: PlantOutputs) -> bytes:
        v = self._templates["EBC1"].copy()
        ix = self._idx["EBC1"]
        for name in ("ASREngCtrlActive", "ASRBrakeCtrlActive", "AntiLockBrakingActive"):
            v[ix[name]] = 0  # Passive: the plant has no wheel slip
        v[ix["EBSBrakeSwitch"]] = 1 if out.brake_switch else 0
        v[ix["BrakePedalPos"]] = _clip(out.brake_pedal_pct, 0.0, 100.0)
        v[ix["SrcAddrssOfCtrllngDvcForBrkCtrl"]] = (
            CONTROLLER_ADDRESS if out.brake_overridden else j1939.SA_BRAKES
        )
        return self.codec.encode("EBC1", v)

    def _lfe1(self, out: PlantOutputs) -> bytes:
        v = self._templates["LFE1"].copy()
        ix = self._idx["LFE1"]
        lph = _clip(out.fuel_rate_lph, 0.0, 3212.75)
        v[ix["EngFuelRate"]] = lph
        if lph > 0.0:
            v[ix["EngInstantaneousFuelEconomy"]] = _clip(
                out.wheel_speed_mps * 3.6 / lph, 0.0, 125.498046875
            )
        return self.codec.encode("LFE1", v)

    def _ssi(self, out: PlantOutputs) -> bytes:
        v = self._templates["SSI"].copy()
        ix = self._idx["SSI"]
        v[ix["PitchAngle"]] = _clip(math.degrees(out.grade_rad), -64.0, 64.51)
        v[ix["PitchAngleFigureOfMerit"]] = 0  # FullyFunctional
        return self.codec.encode("SSI", v)

    def _eec2(self, out: PlantOutputs) -> bytes:
        v = self._templates["EEC2"].copy()
        ix = self._idx["EEC2"]
        pedal = _clip(out.accelerator_pedal_pct, 0.0, 100.0)
        v[ix["AccelPedalPos1"]] = pedal
        v[ix["AccelPedal1LowIdleSwitch"]] = 1 if pedal <= 0.0 else 0
        v[ix["AccelPedalKickdownSwitch"]] = 0
        # SPN 92: indicated actual torque over the indicated maximum at this speed.
        fric = out.nominal_friction_torque_nm
        max_ind = self._full_load_nm_at(out.engine_speed_rpm) + fric
        act_ind = out.actual_engine_torque_nm + fric
        load = 0.0 if max_ind <= 0 else _clip(100.0 * act_ind / max_ind, 0.0, 125.0)
        v[ix["EngPercentLoadAtCurrentSpeed"]] = round(load)
        return self.codec.encode("EEC2", v)

    def _accs(self, out: PlantOutputs) -> bytes:
        v = self._templates["ACCS"].copy()
        ix = self._idx["ACCS"]
        v[ix["LongitudinalAcceleration"]] = _clip(out.longitudinal_accel_mps2, -320.0, 322.55)
        v[ix["LongAccelFigureOfMerit"]] = 0
        return self.codec.encode("ACCS", v)

    def _etc1(self, out: PlantOutputs) -> bytes:
        v = self._templates["ETC1"].copy()
        ix = self._idx["ETC1"]
        v[ix["TransDrivelineEngaged"]] = 1 if out.driveline_engaged else 0
        v[ix["TransShiftInProcess"]] = 1 if out.shift_in_process else 0
        v[ix["TransOutputShaftSpeed"]] = _clip(out.output_shaft_speed_rpm, 0.0, 8031.875)
        v[ix["TransInputShaftSpeed"]] = _clip(out.input_shaft_speed_rpm, 0.0, 8031.875)
        v[ix["PercentClutchSlip"]] = _clip(out.clutch_slip_pct, 0.0, 100.0)
        v[ix["SrcAddrssOfCtrllngDvcForTransCtrl"]] = (
            CONTROLLER_ADDRESS if out.gear_requested else j1939.SA_TRANSMISSION
        )
        return self.codec.encode("ETC1", v)

    def _ccvs1(self, out: PlantOutputs) -> bytes:
        v = self._templates["CCVS1"].copy()
        ix = self._idx["CCVS1"]
        v[ix["WheelBasedVehicleSpeed"]] = _clip(out.wheel_speed_mps * 3.6, 0.0, 250.99609375)
        v[ix["BrakeSwitch"]] = 1 if out.brake_switch else 0
        v[ix["ParkingBrakeSwitch"]] = 0
        v[ix["CruiseCtrlActive"]] = 0
        return self.codec.encode("CCVS1", v)


# --------------------------------------------------------------------------- commands
class TorqueMode:
    """How the plant classified a TSC1 (keys of the node's command counts)."""

    NO_OVERRIDE = "no_override"
    TORQUE_CONTROL = "torque_control"
    LIMIT = "limit"
    SPEED_CONTROL_UNSUPPORTED = "speed_control_unsupported"
    TORQUE_NOT_AVAILABLE = "torque_not_available"


class BrakeMode:
    """How the plant classified an XBR."""

    NO_OVERRIDE = "no_override"
    BRAKE = "brake"
    DEMAND_NOT_AVAILABLE = "demand_not_available"


def interpret_tsc1(msg: Decoded) -> tuple[str, float | None]:
    """(classification, indicated % request) of a valid TSC1 (docs/closed_loop.md).

    Mode 00b no override; 10b torque control; 11b limit; 01b speed control is not supported
    (treated as no override). The request is ``EngRqedTorque_TorqueLimit`` plus the 0.125 %
    ``EngRqedTorqueHighResolution`` (not available → 0).
    """
    mode = msg["EngOverrideCtrlMode"]
    if mode == 2 or mode == 3:
        whole = msg["EngRqedTorque_TorqueLimit"]
        if whole is None:
            return TorqueMode.TORQUE_NOT_AVAILABLE, None
        fract = msg["EngRqedTorqueHighResolution"]
        pct = whole + (fract or 0.0)
        return (TorqueMode.TORQUE_CONTROL if mode == 2 else TorqueMode.LIMIT), pct
    if mode == 1:
        return TorqueMode.SPEED_CONTROL_UNSUPPORTED, None
    return TorqueMode.NO_OVERRIDE, None


def interpret_xbr(msg: Decoded) -> tuple[str, float | None]:
    """(classification, brake demand m/s² <= 0) of a valid XBR.

    ``XBRCtrlMode`` 01b/10b → the service brakes follow ``min(0, ExternalAccelerationDemand)``;
    anything else → the driver's brake pedal.
    """
    mode = msg["XBRCtrlMode"]
    if mode == 1 or mode == 2:
        accel = msg["ExternalAccelerationDemand"]
        if accel is None:
            return BrakeMode.DEMAND_NOT_AVAILABLE, None
        return BrakeMode.BRAKE, min(0.0, accel)
    return BrakeMode.NO_OVERRIDE, None


_TC1_REQUESTS = {
    TC1_UPSHIFT_1: ("up", GearRequest.UP),
    TC1_DOWNSHIFT_1: ("down", GearRequest.DOWN),
    TC1_HOLD: ("hold", GearRequest.HOLD),
}


def interpret_tc1(msg: Decoded) -> tuple[str, GearRequest]:
    """(classification, gear request) of a valid TC1: upshift 1 / downshift 1 / hold act;
    take-no-action and anything else (a specific gear, park, ...) leave the gearbox's own
    schedule in charge."""
    value = msg["TransRequestedGear"]
    if value is None:
        return "no_action", GearRequest.NONE
    raw = round(value) + _TC1_OFFSET
    return _TC1_REQUESTS.get(raw, ("other", GearRequest.NONE))


def actuator_command(
    tsc1: tuple[str, float | None] | None,
    xbr: tuple[str, float | None] | None,
    tc1: tuple[str, GearRequest] | None,
    *,
    drivers_demand_nm: float,
    friction_nm_bus: float,
    encoder: SensorEncoder,
) -> ActuatorCommand:
    """The period's :class:`ActuatorCommand` from the interpreted fresh commands (``None`` =
    no fresh command of that kind: that actuator runs the plant's baseline)."""
    engine = None
    if tsc1 is not None and tsc1[1] is not None:
        net = encoder.net_torque_nm(tsc1[1], friction_nm_bus)
        engine = net if tsc1[0] == TorqueMode.TORQUE_CONTROL else min(drivers_demand_nm, net)
    brake = None if xbr is None else xbr[1]
    gear = GearRequest.NONE if tc1 is None else tc1[1]
    return ActuatorCommand(engine, brake, gear)
