"""The controller's view of the bus: the latest decoded value of every plant message, stamped on
the control clock, and the supervisor's readings built from it (``controller.run`` drives it).

Kept apart from the process loop so the cycle's input side can be reused as it is by the
in-process pipeline evaluation and the hot-path benchmark.
"""

from __future__ import annotations

import math

import can

from controller import j1939
from controller import supervisor as sv
from controller.codec import Codec
from controller.pipeline import Readings
from controller.tp import BamReassembler

TRIGGER = "CCVS1"
PLANT_MESSAGES = (
    "EEC1",
    "EEC2",
    "EEC3",
    "EBC1",
    "CCVS1",
    "ETC1",
    "ETC2",
    "LFE1",
    "ACCS",
    "SSI",
    "EcoSwitches",
)

_STATUS = {
    j1939.Status.VALID: sv.SignalStatus.VALID,
    j1939.Status.NOT_AVAILABLE: sv.SignalStatus.NOT_AVAILABLE,
    j1939.Status.ERROR: sv.SignalStatus.ERROR,
}


def can_filters(codec: Codec) -> list[dict]:
    """Acceptance filters: the plant's messages (PGN + SA, any priority), BAM, and anything
    carrying our own source address (to detect an address conflict)."""
    out = []
    for name in (*PLANT_MESSAGES, "TP_CM", "TP_DT"):
        fid = codec[name].frame_id
        out.append({"can_id": fid & 0x03FFFFFF, "can_mask": 0x03FFFFFF, "extended": True})
    out.append({"can_id": j1939.SA_CONTROLLER, "can_mask": 0xFF, "extended": True})
    return out


#: What :meth:`BusInputs.readings` decodes: Readings field -> (message, signal, scale, extra
#: signal added to the value). One table, so the per-cycle loop does no name lookups.
READING_SIGNALS: tuple[tuple[str, str, str, float, str | None], ...] = (
    ("vehicle_speed_kph", "CCVS1", "WheelBasedVehicleSpeed", 1.0, None),
    ("brake_switch", "CCVS1", "BrakeSwitch", 1.0, None),
    ("accel_mps2", "ACCS", "LongitudinalAcceleration", 1.0, None),
    ("accel_pedal_pct", "EEC2", "AccelPedalPos1", 1.0, None),
    ("max_available_pct", "EEC2", "ActMaxAvailEngPercentTorque", 1.0, None),
    ("brake_pedal_pct", "EBC1", "BrakePedalPos", 1.0, None),
    ("engine_speed_rpm", "EEC1", "EngSpeed", 1.0, None),
    ("driver_demand_pct", "EEC1", "DriversDemandEngPercentTorque", 1.0, None),
    ("actual_torque_pct", "EEC1", "ActualEngPercentTorque", 1.0, "ActualEngPercentTorqueFract"),
    ("friction_pct", "EEC3", "NominalFrictionPercentTorque", 1.0, None),
    ("current_gear", "ETC2", "TransCurrentGear", 1.0, None),
    ("selected_gear", "ETC2", "TransSelectedGear", 1.0, None),
    ("shift_in_process", "ETC1", "TransShiftInProcess", 1.0, None),
    ("output_shaft_speed_rpm", "ETC1", "TransOutputShaftSpeed", 1.0, None),
    ("driveline_engaged", "ETC1", "TransDrivelineEngaged", 1.0, None),
    ("clutch_slip_pct", "ETC1", "PercentClutchSlip", 1.0, None),
    ("grade_rad", "SSI", "PitchAngle", math.pi / 180.0, None),
)
_NEVER_RECEIVED = sv.Reading(math.nan, math.inf, sv.SignalStatus.NOT_AVAILABLE)


class BusInputs:
    """Latest decoded value of every plant message, stamped on the control clock."""

    def __init__(self, codec: Codec):
        self.codec = codec
        self.latest: dict[str, object] = {}
        self.stamp: dict[str, float] = {}
        self.reference_torque_nm: float | None = None
        self.bam = BamReassembler()
        self.foreign_sa_frames = 0
        self.frames = 0
        self._ec1_id = codec["EC1"].frame_id
        by_message: dict[str, list] = {}
        for field_name, message, sig, scale, extra in READING_SIGNALS:
            index = codec[message].index
            by_message.setdefault(message, []).append(
                (field_name, sig, index[sig], scale, -1 if extra is None else index[extra])
            )
        self._table = tuple((m, tuple(rows)) for m, rows in by_message.items())
        """(message, ((field, signal, value index, scale, extra index or -1), ...)) per message."""
        self._health_messages = tuple(
            (pgn, codec.messages[pgn.name]) for pgn in sv.Pgn if pgn.name in codec.messages
        )
        self._health_cache: dict[sv.Pgn, tuple[tuple[int, int, int, int], sv.FrameHealth]] = {}

    def ingest(self, msg: can.Message, stamp_s: float) -> str | None:
        """Decode one received frame; returns its message name if it decoded."""
        self.frames += 1
        can_id, data, extended = msg.arbitration_id, bytes(msg.data), msg.is_extended_id
        if extended and (can_id & 0xFF) == j1939.SA_CONTROLLER:
            self.foreign_sa_frames += 1  # we never receive our own frames: someone else uses 0x27
            return None
        if extended and BamReassembler.is_tp(can_id):
            done = self.bam.feed(can_id, data, stamp_s)
            if done is None:
                return None
            pgn, sa, payload = done
            if pgn != 0xFEE3 or sa != j1939.SA_ENGINE:
                return None
            can_id, data = self._ec1_id, payload
        d = self.codec.decode(can_id, data, extended)
        if d is None:
            return None
        name = d.message.layout.name
        self.latest[name] = d
        self.stamp[name] = stamp_s
        if name == "EC1" and d["EngReferenceTorque"]:
            self.reference_torque_nm = float(d["EngReferenceTorque"])
        return name

    def reading(self, now_s: float, message: str, signal: str, scale: float = 1.0, extra=None):
        d = self.latest.get(message)
        if d is None:
            return _NEVER_RECEIVED
        index = d.message.index
        return self._reading(
            d,
            max(0.0, now_s - self.stamp[message]),
            signal,
            index[signal],
            scale,
            -1 if extra is None else index[extra],
        )

    @staticmethod
    def _reading(d, age: float, signal: str, i: int, scale: float, extra: int) -> sv.Reading:
        """One signal of a decoded frame as a Reading (status from the raw value if not data)."""
        v = d.values[i]
        if v is None:
            st = _STATUS.get(d.status_of(signal), sv.SignalStatus.IMPLAUSIBLE)
            return sv.Reading(math.nan, age, st)
        v = float(v)
        if extra >= 0:
            fx = d.values[extra]
            v += float(fx) if fx is not None else 0.0
        return sv.Reading(v * scale, age)

    def frame_health(self) -> dict:
        """Cumulative frame counts per PGN; a FrameHealth is rebuilt only when its counts move."""
        st = self.codec.stats
        cache = self._health_cache
        out = {}
        for pgn, cm in self._health_messages:
            name = cm.layout.name
            key = (
                cm.decoded_count,
                st.bad_length.get(name, 0),
                st.bad_counter.get(name, 0),
                st.bad_checksum.get(name, 0),
            )
            hit = cache.get(pgn)
            if hit is None or hit[0] != key:
                hit = cache[pgn] = (key, sv.FrameHealth(*key))
            out[pgn] = hit[1]
        return out

    def readings(self, now_s: float, send_failed: bool = False, bus_lost: bool = False) -> Readings:
        values: dict[str, sv.Reading] = {}
        latest, stamp, reading = self.latest, self.stamp, self._reading
        for message, rows in self._table:
            d = latest.get(message)
            if d is None:
                for row in rows:
                    values[row[0]] = _NEVER_RECEIVED
                continue
            age = max(0.0, now_s - stamp[message])
            for field_name, sig, i, scale, extra in rows:
                values[field_name] = reading(d, age, sig, i, scale, extra)
        sw = latest.get("EcoSwitches")
        eco = bool(sw is not None and sw["EcoAssistEnableSwitch"] == 1)
        if values["max_available_pct"].status is not sv.SignalStatus.VALID:
            values["max_available_pct"] = None
        return Readings(
            now_s=now_s,
            **values,
            reference_torque_nm=self.reference_torque_nm,
            eco_enable=eco,
            frame_health=self.frame_health(),
            foreign_sa_frame=self.foreign_sa_frames > 0,
            send_failed=send_failed,
            bus_lost=bus_lost,
        )
