"""Supervisor commands -> the controller's frames: TSC1, XBR, TC1, EcoStatus, behaviour frames.

One job: encode with the codec and keep the message counters (TSC1 0-7, XBR 0-15, the EcoStatus
heartbeat, the behaviour step). Used by the controller process (``controller.run``) and by the
in-process twin of the bus path (``plant_sim.pipeline_eval``).
"""

from __future__ import annotations

import math

import numpy as np

from controller import supervisor as sv
from controller.codec import Codec

GEAR_NAMES = {
    sv.GearRequest.UPSHIFT_1: "Upshift1",
    sv.GearRequest.DOWNSHIFT_1: "Downshift1",
    sv.GearRequest.HOLD: "HoldCurrentGear",
    sv.GearRequest.TAKE_NO_ACTION: "TakeNoAction",
}


class CommandEncoder:
    """Supervisor commands → TSC1 / XBR / TC1 / EcoStatus / behaviour frames (with counters)."""

    def __init__(self, codec: Codec, policy_id: int):
        self.codec = codec
        self.policy_id = policy_id & 0xFFFFFFFF
        self.tsc1_counter = 0
        self.xbr_counter = 0
        self.heartbeat = 0
        self.step = 0

    def tsc1(self, cmd: sv.Command) -> tuple[int, bytes]:
        if (
            cmd.override_mode is sv.OverrideMode.TORQUE_CONTROL
            and cmd.engine_torque_pct is not None
        ):
            pct = min(max(cmd.engine_torque_pct, -125.0), 125.0)
            whole = math.floor(pct)
            values = {
                "EngOverrideCtrlMode": "TorqueControl",
                "EngRqedTorque_TorqueLimit": whole,
                "EngRqedTorqueHighResolution": min(0.875, round((pct - whole) / 0.125) * 0.125),
            }
        else:
            values = {"EngOverrideCtrlMode": "OverrideDisabled"}
        values.update(
            EngRqedSpeedCtrlConditions=0,
            OverrideCtrlModePriority="LowPriority",
            TSC1TransmissionRate="StandardRate10ms",
            TSC1ControlPurpose="P32TemporaryPowerTrainControl",
        )
        data = self.codec.encode("TSC1", values, counter=self.tsc1_counter)
        self.tsc1_counter = (self.tsc1_counter + 1) % 8
        return self.codec["TSC1"].frame_id, data

    def xbr(self, cmd: sv.Command) -> tuple[int, bytes]:
        active = cmd.brake_accel_mps2 is not None and cmd.brake_accel_mps2 < 0
        values = {
            "ExternalAccelerationDemand": max(cmd.brake_accel_mps2, -15.687) if active else 0.0,
            "XBREBIMode": "NoEnduranceBrakeIntegration",
            "XBRPriority": "LowPriority",
            "XBRCtrlMode": "AccelerationControlMaximum" if active else "OverrideDisabled",
            "XBRUrgency": 100.0 if active else 0.0,
        }
        data = self.codec.encode("XBR", values, counter=self.xbr_counter)
        self.xbr_counter = (self.xbr_counter + 1) % 16
        return self.codec["XBR"].frame_id, data

    def tc1(self, cmd: sv.Command) -> tuple[int, bytes]:
        data = self.codec.encode("TC1", {"TransRequestedGear": GEAR_NAMES[cmd.gear_request]})
        return self.codec["TC1"].frame_id, data

    def status(self, cmd: sv.Command, model_ok: bool) -> tuple[int, bytes]:
        values = {
            "EcoMode": int(cmd.mode),
            "EcoHeartbeatCounter": self.heartbeat,
            "EcoFaultFlags": int(cmd.causes) & 0xFFFF,
            "EcoPolicyId": self.policy_id if model_ok else 0,
            "EcoLastReason": min(cmd.reason_code, 250),
        }
        self.heartbeat = (self.heartbeat + 1) % 16
        return self.codec["EcoStatus"].frame_id, self.codec.encode("EcoStatus", values)

    def behaviour(self, action) -> list[tuple[int, bytes]]:
        step = self.step
        self.step = (self.step + 1) % 16
        clip = np.clip
        tq = {
            "BhvTorqueAction": float(clip(action.torque_norm[0], -1.0, 1.0)),
            "BhvTorqueMean": float(clip(action.torque_mean[0], -1.0, 1.0)),
            "BhvTorqueStd": float(clip(action.torque_std[0], 0.0, 1.00375)),
            "BhvStepCounter": step,
            "BhvLogProb": float(clip(action.log_prob[0], -60.0, 4.255)),
        }
        p = clip(action.gear_probs[0], 0.0, 1.0)
        gr = {
            "BhvGearAction": int(action.gear_cmd[0]) + 1,
            "BhvGearStepCounter": step,
            "BhvGearProbDown": float(p[0]),
            "BhvGearProbHold": float(p[1]),
            "BhvGearProbUp": float(p[2]),
            "BhvPolicyTag": self.policy_id & 0xFF,
        }
        c = self.codec
        return [
            (c["EcoBhvTorque"].frame_id, c.encode("EcoBhvTorque", tq)),
            (c["EcoBhvGear"].frame_id, c.encode("EcoBhvGear", gr)),
        ]
