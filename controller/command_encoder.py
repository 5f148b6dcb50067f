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


#: The fixed TSC1 fields of every frame we send (J1939-71 names from the DBC's value tables).
TSC1_FIXED = {
    "EngRqedSpeedCtrlConditions": 0,
    "OverrideCtrlModePriority": "LowPriority",
    "TSC1TransmissionRate": "StandardRate10ms",
    "TSC1ControlPurpose": "P32TemporaryPowerTrainControl",
}
#: The fixed XBR fields.
XBR_FIXED = {"XBREBIMode": "NoEnduranceBrakeIntegration", "XBRPriority": "LowPriority"}


def _template(codec: Codec, message: str, named: dict) -> list:
    """``named`` in the message's signal order (``None`` = not available), with value-table
    names turned into their raw numbers where the codec's fast path takes them (scale 1, offset
    0, inside the DBC range): the same raw bits as the name, without the checked slow path."""
    cm = codec[message]
    out: list = [None] * len(cm.layout.signals)
    for name, value in named.items():
        sig = cm.layout.signals[cm.index[name]]
        if value.__class__ is str:
            raw = {v: k for k, v in sig.choices.items()}[value]
            lo = -math.inf if sig.minimum is None else sig.minimum
            hi = math.inf if sig.maximum is None else sig.maximum
            if sig.scale == 1 and sig.offset == 0 and lo <= raw <= hi:
                value = raw
        out[cm.index[name]] = value
    return out


class CommandEncoder:
    """Supervisor commands → TSC1 / XBR / TC1 / EcoStatus / behaviour frames (with counters).

    Every cycle sends these frames, so the per-cycle work is kept to what changes: the
    hand-back TSC1 and XBR (one frame per counter value) and the four TC1 requests are encoded
    once here; an active TSC1 or XBR and EcoStatus are encoded from prepared value lists in
    signal order (the codec's fast path) instead of name-keyed dicts.
    """

    def __init__(self, codec: Codec, policy_id: int):
        self.codec = codec
        self.policy_id = policy_id & 0xFFFFFFFF
        self.tsc1_counter = 0
        self.xbr_counter = 0
        self.heartbeat = 0
        self.step = 0
        self._ids = {n: codec[n].frame_id for n in ("TSC1", "XBR", "TC1", "EcoStatus")}
        tsc1_off = {"EngOverrideCtrlMode": "OverrideDisabled", **TSC1_FIXED}
        self._tsc1_off = [codec.encode("TSC1", tsc1_off, counter=k) for k in range(8)]
        xbr_off = {
            "ExternalAccelerationDemand": 0.0,
            **XBR_FIXED,
            "XBRCtrlMode": "OverrideDisabled",
            "XBRUrgency": 0.0,
        }
        self._xbr_off = [codec.encode("XBR", xbr_off, counter=k) for k in range(16)]
        self._tc1 = {
            g: codec.encode("TC1", {"TransRequestedGear": name}) for g, name in GEAR_NAMES.items()
        }
        self._tsc1_on = _template(
            codec, "TSC1", {"EngOverrideCtrlMode": "TorqueControl", **TSC1_FIXED}
        )
        tsc1 = codec["TSC1"].index
        self._i_torque = tsc1["EngRqedTorque_TorqueLimit"]
        self._i_torque_hr = tsc1["EngRqedTorqueHighResolution"]
        self._xbr_on = _template(
            codec,
            "XBR",
            {**XBR_FIXED, "XBRCtrlMode": "AccelerationControlMaximum", "XBRUrgency": 100.0},
        )
        self._i_demand = codec["XBR"].index["ExternalAccelerationDemand"]
        self._status = _template(codec, "EcoStatus", {})
        self._status_encode = codec["EcoStatus"].encode_values
        st = codec["EcoStatus"].index
        self._i_status = tuple(
            st[n]
            for n in (
                "EcoMode",
                "EcoHeartbeatCounter",
                "EcoFaultFlags",
                "EcoPolicyId",
                "EcoLastReason",
            )
        )

    def tsc1(self, cmd: sv.Command) -> tuple[int, bytes]:
        counter = self.tsc1_counter
        self.tsc1_counter = (counter + 1) % 8
        if (
            cmd.override_mode is sv.OverrideMode.TORQUE_CONTROL
            and cmd.engine_torque_pct is not None
        ):
            pct = min(max(cmd.engine_torque_pct, -125.0), 125.0)
            whole = math.floor(pct)
            values = self._tsc1_on
            values[self._i_torque] = whole
            values[self._i_torque_hr] = min(0.875, round((pct - whole) / 0.125) * 0.125)
            data = self.codec.encode("TSC1", values, counter=counter)
        else:
            data = self._tsc1_off[counter]
        return self._ids["TSC1"], data

    def xbr(self, cmd: sv.Command) -> tuple[int, bytes]:
        counter = self.xbr_counter
        self.xbr_counter = (counter + 1) % 16
        if cmd.brake_accel_mps2 is not None and cmd.brake_accel_mps2 < 0:
            values = self._xbr_on
            values[self._i_demand] = max(cmd.brake_accel_mps2, -15.687)
            data = self.codec.encode("XBR", values, counter=counter)
        else:
            data = self._xbr_off[counter]
        return self._ids["XBR"], data

    def tc1(self, cmd: sv.Command) -> tuple[int, bytes]:
        return self._ids["TC1"], self._tc1[cmd.gear_request]

    def status(self, cmd: sv.Command, model_ok: bool) -> tuple[int, bytes]:
        values = self._status
        i_mode, i_beat, i_flags, i_id, i_reason = self._i_status
        values[i_mode] = int(cmd.mode)
        values[i_beat] = self.heartbeat
        values[i_flags] = int(cmd.causes) & 0xFFFF
        values[i_id] = self.policy_id if model_ok else 0
        values[i_reason] = min(cmd.reason_code, 250)
        self.heartbeat = (self.heartbeat + 1) % 16
        return self._ids["EcoStatus"], self._status_encode(values)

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
