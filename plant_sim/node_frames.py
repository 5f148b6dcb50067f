"""The plant node's frames: the sensor burst it sends and the commands it takes.

:class:`NodeFrames` turns :class:`~plant_sim.vehicle.PlantOutputs` into the contract's frames
(docs/closed_loop.md; the conversions themselves are :mod:`plant_sim.frames`), sends EEC3 and
EC1 on their sim-time schedule (:mod:`plant_sim.schedule`), and turns received TSC1 / XBR / TC1
into the period's :class:`~plant_sim.vehicle.ActuatorCommand`. Every frame sent or received is
counted in the node's :class:`~plant_sim.node_report.NodeStats`. No clock and no waiting here:
that is the loop's job (:mod:`plant_sim.node_loop`).
"""

from __future__ import annotations

import time

from controller.codec import Codec, Decoded
from plant_sim.bus_link import BusLink
from plant_sim.eco_switch import EcoSwitchDriver
from plant_sim.frames import (
    BURST_ORDER,
    CONTROLLER_ADDRESS,
    PLANT_ADDRESSES,
    TRIGGER_MESSAGE,
    SensorEncoder,
    actuator_command,
    interpret_tc1,
    interpret_tsc1,
    interpret_xbr,
)
from plant_sim.node_report import FRESH_TC1, FRESH_TSC1, FRESH_XBR, NodeStats
from plant_sim.schedule import EC1_PERIOD_S, EEC3_PERIOD_S, Schedule
from plant_sim.vehicle import ActuatorCommand, GearRequest, PlantOutputs

#: The controller's commands the plant applies.
COMMANDS = ("TSC1", "XBR", "TC1")
_INTERPRET = {"TSC1": interpret_tsc1, "XBR": interpret_xbr, "TC1": interpret_tc1}


class NodeFrames:
    """Encode and send the plant's signals; receive, count and keep the controller's commands."""

    def __init__(
        self,
        codec: Codec,
        encoder: SensorEncoder,
        link: BusLink,
        stats: NodeStats,
        eco: EcoSwitchDriver,
        verifier=None,
    ) -> None:
        self.codec = codec
        self.verifier = verifier
        """A ``controller.secoc.Verifier``: commands count only once their EcoAuth verifies."""
        self.encoder = encoder
        self.link = link
        self.stats = stats
        self.eco = eco
        """The driver's hand on the eco switch: the EcoSwitches position per sim time."""
        self._ids = encoder.frame_ids
        self._timeouts_s = {
            n: (codec[n].layout.timeout_ms or 3 * (codec[n].layout.cycle_time_ms or 100)) / 1000.0
            for n in COMMANDS
        }
        self._friction_pct = 0
        self.friction_nm = 0.0
        """Friction torque as the bus carries it (last EEC3 sent): converts TSC1 percentages."""
        self.restart_schedule()
        self.commands: dict[str, tuple] = {}
        """Latest command per message: (interpretation, receive time on perf_counter)."""
        self.fresh_mask = 0
        """``FRESH_*`` bits of the last :meth:`actuator_command`."""

    # ------------------------------------------------------------------ send
    def restart_schedule(self) -> None:
        """EEC3 and EC1 are due again with the next burst (start-up, period 0)."""
        self._eec3 = Schedule(EEC3_PERIOD_S)
        self._ec1 = Schedule(EC1_PERIOD_S)

    def send_message(self, name: str, out: PlantOutputs) -> None:
        """Encode and send one message of the burst (EC1 as a BAM transport)."""
        enc = self.encoder
        if name == "EEC1":
            data = enc.eec1(out, self.friction_nm)
        elif name == "EEC3":
            self._friction_pct = enc.friction_pct_on_bus(out.nominal_friction_torque_nm)
            self.friction_nm = enc.friction_nm_of_pct(self._friction_pct)
            data = enc.eec3(self._friction_pct)
        elif name == "EcoSwitches":
            data = enc.eco_switches(self.eco.switch(out.time_s))
            self.stats.eco_presses = self.eco.presses
        elif name == "EC1":
            for can_id, frame in enc.ec1_frames():
                self.link.send(can_id, frame)
                self.stats.sent["TP_CM" if (can_id >> 16) & 0xFF == 0xEC else "TP_DT"] += 1
            self.stats.sent["EC1"] += 1
            return
        else:
            data = enc.encode(name, out)
        self.link.send(self._ids[name], data)
        self.stats.sent[name] += 1

    def send_burst(self, out: PlantOutputs, due: set[str] | None = None) -> None:
        """The period's burst in contract order (``due`` restricts it; CCVS1 last)."""
        eec3 = self._eec3.due(out.time_s)
        ec1 = self._ec1.due(out.time_s)
        with self.link.group():
            for name in BURST_ORDER:
                if name == "EEC3" and not eec3:
                    continue
                if name == "EC1" and not ec1:
                    continue
                if due is not None and name not in due and name not in ("EEC3", "EC1"):
                    continue
                self.send_message(name, out)

    def resend_first_burst(self, out: PlantOutputs, trigger: bool = True) -> None:
        """Start-up: the t = 0 burst again (EEC3 and EC1 included), for a late controller.

        ``trigger=False`` leaves out the trigger frame (CCVS1): in lockstep a controller that
        heard a start-up trigger would run one cycle more than one that subscribed a moment
        later, and its control clock (and so its eco entry and gear decision phase) would run
        one period ahead of the plant's; it announces itself without one."""
        self.restart_schedule()
        self.send_burst(out, None if trigger else set(BURST_ORDER) - {TRIGGER_MESSAGE})

    # ------------------------------------------------------------------ receive
    def receive(self, msg) -> Decoded | None:
        """Account for one received frame and keep the controller's commands.

        Returns the decoded EcoStatus of the controller (the loop's synchronisation), else None.
        """
        st = self.stats
        if msg.is_error_frame:
            st.error_frames += 1
            return None
        if msg.is_remote_frame:
            st.remote_frames += 1
            return None
        can_id = msg.arbitration_id
        if msg.is_extended_id and (can_id & 0xFF) in PLANT_ADDRESSES:
            cm = self.codec.lookup(can_id)
            st.foreign_plant_address[cm.name if cm else f"0x{can_id:08X}"] += 1
            return None
        d = self.codec.decode(can_id, bytes(msg.data), msg.is_extended_id)
        if d is None:
            return None  # counted by the codec (unknown ID, length, checksum, counter)
        name = d.name
        st.received[name] += 1
        if can_id & 0xFF != CONTROLLER_ADDRESS:
            return None
        if name in _INTERPRET:
            meaning = _INTERPRET[name](d)
            if self.verifier is None:
                self.commands[name] = (meaning, time.perf_counter())
            else:  # held until its authenticator verifies (controller.secoc)
                self.verifier.hold(name, bytes(msg.data), meaning)
        elif name == "EcoAuth" and self.verifier is not None:
            for n, meaning in self.verifier.verify(bytes(msg.data)):
                self.commands[n] = (meaning, time.perf_counter())
        elif name == "EcoStatus":
            return d
        return None

    def actuator_command(self, out: PlantOutputs, now: float | None) -> ActuatorCommand:
        """The period's ActuatorCommand from fresh commands (``now`` None: lockstep window,
        every command received since the last step counts). Counts the period's kind."""
        fresh = {}
        for name in COMMANDS:
            entry = self.commands.get(name)
            if entry is not None and (now is None or now - entry[1] <= self._timeouts_s[name]):
                fresh[name] = entry[0]
        st = self.stats
        tsc1, xbr, tc1 = fresh.get("TSC1"), fresh.get("XBR"), fresh.get("TC1")
        self.fresh_mask = (
            (FRESH_TSC1 if tsc1 else 0) | (FRESH_XBR if xbr else 0) | (FRESH_TC1 if tc1 else 0)
        )
        st.commands["TSC1"][tsc1[0] if tsc1 else "missing"] += 1
        st.commands["XBR"][xbr[0] if xbr else "missing"] += 1
        st.commands["TC1"][tc1[0] if tc1 else "missing"] += 1
        cmd = actuator_command(
            tsc1,
            xbr,
            tc1,
            drivers_demand_nm=out.drivers_demand_engine_torque_nm,
            friction_nm_bus=self.friction_nm,
            encoder=self.encoder,
        )
        overriding = (
            cmd.engine_torque_request_nm is not None
            or cmd.brake_demand_mps2 is not None
            or cmd.gear_request is not GearRequest.NONE
        )
        if overriding:
            st.override_periods += 1
        elif fresh:
            st.passive_periods += 1
        else:
            st.fallback_periods += 1
        return cmd
