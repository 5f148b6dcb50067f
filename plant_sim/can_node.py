"""``ecoshift plant``: the simulated truck as a node on the CAN bus (docs/closed_loop.md).

    ecoshift plant -i remote -c ws://127.0.0.1:54701/ --cycle hudds --json out.json --log run.blf

One vehicle of :class:`plant_sim.vehicle.SingleVehiclePlant` plays the engine (0x00), the
transmission (0x03), the brakes (0x0B) and the cab (0x17). Every control period it sends the
sensor burst of the contract (CCVS1 last: the controller's trigger), takes the TSC1 / XBR / TC1
that the controller (0x27) sent for that period, and advances the physics by one period. Where
no fresh command arrived, that actuator runs the plant's own baseline (the driver's demand and
the gearbox's schedule), and the period is counted.

Two clocks:

* **lockstep** (default): as fast as the loop runs. While a controller is *present* (an
  EcoStatus seen in the last 3 periods, or one found at start-up within
  ``--wait-for-controller``) the plant waits for the period's EcoStatus ("commands complete"),
  at most ``--command-timeout`` seconds of wall time. With no controller on the bus it never
  waits. The plant counts one EcoStatus per trigger; after a timeout, or when a controller
  appears mid-run, it first waits until the bus is quiet (no EcoStatus for
  ``QUIET_S``) so that a late answer to an old trigger is not taken for this period's.
* **real time** (``--realtime``): sends at the DBC rates on the wall clock (CCVS1 and EEC3 on
  control-period ticks, see :func:`rate_ticks`) and applies the latest commands younger than
  their ``EcoTimeoutMs`` (TSC1 30 ms, XBR 60 ms, TC1 150 ms).

Same commands per period give the same trajectory in both clocks: values change only at period
boundaries, and EEC3 (whose friction torque converts TSC1 percentages, :mod:`plant_sim.frames`)
is sent on the same sim-time schedule in both.

Exit codes: 0 run completed; 1 the bus failed mid-run (one line on stderr; the log and the JSON
of what ran are still written); 2 bad arguments or no bus; 130 interrupted (also flushed).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.bus import BusError, BusUnavailableError, CanPort, add_bus_arguments, open_bus
from controller.codec import Codec
from controller.j1939 import FOLDS
from plant_sim.bus_link import BusLink, LogFileError, open_log_writer
from plant_sim.cycles import Cycle, CycleError, load_cycle, shipped_cycle_names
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
from plant_sim.metrics import JSON_KEYS, RunMetrics, operating_points
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile, GradeProfileError, load_grade_profile
from plant_sim.vehicle import ActuatorCommand, GearRequest, PlantOutputs, SingleVehiclePlant

#: Lockstep: how long the bus must stay free of EcoStatus before the plant (re)synchronises
#: with a controller (after a timeout, or when one appears mid-run).
QUIET_S = 0.05
#: A controller is present while an EcoStatus arrived within this many periods.
PRESENCE_PERIODS = 3
#: Real time: the base tick (ETC1's 10 ms, the fastest DBC rate).
BASE_TICK_S = 0.01
#: Lockstep log stamps: frames of one period are spaced by this (then compressed so they
#: never reach the next period).
LOG_STEP_S = 1e-5
#: Sim-time schedules of the messages slower than the control period.
EEC3_PERIOD_S = 0.25
EC1_PERIOD_S = 5.0
#: Trace columns recorded per period (state after the step).
TRACE_FIELDS = (
    "time_s",
    "position_m",
    "speed_mps",
    "accel_mps2",
    "accel_des_mps2",
    "gear",
    "selected_gear",
    "engine_speed_rpm",
    "engine_torque_nm",
    "engine_request_nm",
    "brake_torque_nm",
    "fuel_rate_gps",
    "gap_m",
    "torque_overridden",
    "brake_overridden",
    "gear_requested",
    "shift_overridden",
    "fresh_commands",
    "max_lateness_s",
)
#: ``fresh_commands`` bits: which commands were fresh (and applied) in the period.
FRESH_TSC1, FRESH_XBR, FRESH_TC1 = 1, 2, 4


class NodeConfigError(ValueError):
    """A plant node option is invalid (the message names it and its value)."""


@dataclass(frozen=True)
class NodeConfig:
    """How the plant node runs. Defaults are the contract's (docs/closed_loop.md)."""

    realtime: bool = False
    """Follow the wall clock (HIL) instead of lockstep."""
    control_period_s: float = 0.1
    """Control period T: one sensor burst, one physics step (the policy's control_period_s)."""
    command_timeout_s: float = 0.5
    """Lockstep: the longest wall-clock wait for a period's EcoStatus. Generous on purpose: a
    lockstep run is for reproducible results, and a loaded 2-core machine can stall a
    controller for tens of ms; a dead controller costs at most 3 timeouts before the plant
    stops waiting for it."""
    wait_for_controller_s: float = 0.0
    """At start-up, repeat the first burst for up to this long until a controller answers.
    0: start at once (a controller started later joins mid-run)."""
    seed: int | None = None
    """Seed of the lead-speed randomisation."""
    randomize_lead: bool = False
    """Randomise the lead's speed every 60 s (training traffic)."""
    eco_enable_after_s: float | None = 1.5
    """Sim time at which the driver switches eco-assist on (EcoSwitches); None: never. The
    supervisor wants a rising edge after a healthy start, hence not at t = 0."""
    max_periods: int | None = None
    """Stop after this many control periods (None: the whole cycle)."""
    tsc1_fold: str = "da2018"
    """TSC1 checksum fold, shared with the controller (docs/can.md)."""

    def __post_init__(self) -> None:
        for name in ("control_period_s", "command_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise NodeConfigError(f"{name} must be > 0, got {value!r}")
        if not (math.isfinite(self.wait_for_controller_s) and self.wait_for_controller_s >= 0):
            raise NodeConfigError(
                f"wait_for_controller_s must be >= 0, got {self.wait_for_controller_s!r}"
            )
        ticks = self.control_period_s / BASE_TICK_S
        if abs(ticks - round(ticks)) > 1e-9:
            raise NodeConfigError(
                f"control_period_s must be a multiple of {BASE_TICK_S} s, "
                f"got {self.control_period_s!r}"
            )
        if self.eco_enable_after_s is not None and not self.eco_enable_after_s >= 0:
            raise NodeConfigError(
                f"eco_enable_after_s must be >= 0 or None, got {self.eco_enable_after_s!r}"
            )
        if self.max_periods is not None and self.max_periods < 1:
            raise NodeConfigError(f"max_periods must be >= 1, got {self.max_periods!r}")
        if self.tsc1_fold not in FOLDS:
            raise NodeConfigError(f"tsc1_fold must be one of {list(FOLDS)}, got {self.tsc1_fold!r}")

    @property
    def clock(self) -> str:
        return "realtime" if self.realtime else "lockstep"


@dataclass
class NodeStats:
    """Everything the node counts; ``as_dict`` is the JSON "bus" section."""

    clock: str = "lockstep"
    periods: int = 0
    override_periods: int = 0
    """Periods where at least one controller command was applied."""
    passive_periods: int = 0
    """Fresh commands arrived but none overrode (TSC1 00b, XBR off, TC1 take no action)."""
    fallback_periods: int = 0
    """No fresh command at all: the plant's own baseline ran (stale or missing)."""
    commands: dict = field(
        default_factory=lambda: {"TSC1": Counter(), "XBR": Counter(), "TC1": Counter()}
    )
    sent: Counter = field(default_factory=Counter)
    received: Counter = field(default_factory=Counter)
    foreign_plant_address: Counter = field(default_factory=Counter)
    """Frames with one of the plant's source addresses that the plant did not send."""
    error_frames: int = 0
    remote_frames: int = 0
    status_frames: int = 0
    status_modes: Counter = field(default_factory=Counter)
    policy_id: int | None = None
    controller_first_period: int | None = None
    controller_timeouts: int = 0
    resyncs: int = 0
    unsolicited_status: int = 0
    startup_bursts: int = 0
    startup_wait_s: float = 0.0
    wait_time_s: float = 0.0
    late_ticks: int = 0
    max_lateness_s: float = 0.0
    wall_time_s: float = 0.0
    sim_time_s: float = 0.0

    def as_dict(self, codec: Codec) -> dict:
        rtf = self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else None
        rejected = codec.stats.as_dict()
        rejected.pop("decoded", None)
        rejected["foreign_plant_address"] = dict(self.foreign_plant_address)
        rejected["error_frames"] = self.error_frames
        rejected["remote_frames"] = self.remote_frames
        return {
            "clock": self.clock,
            "periods": self.periods,
            "override_periods": self.override_periods,
            "passive_periods": self.passive_periods,
            "fallback_periods": self.fallback_periods,
            "commands": {k: dict(v) for k, v in self.commands.items()},
            "sent": dict(self.sent),
            "received": dict(self.received),
            "rejected": rejected,
            "controller": {
                "seen": self.controller_first_period is not None,
                "first_period": self.controller_first_period,
                "status_frames": self.status_frames,
                "modes": dict(self.status_modes),
                "policy_id": None if self.policy_id is None else f"0x{self.policy_id:08X}",
                "timeouts": self.controller_timeouts,
                "resyncs": self.resyncs,
                "unsolicited_status": self.unsolicited_status,
            },
            "controller_timeouts": self.controller_timeouts,
            "startup_bursts": self.startup_bursts,
            "startup_wait_s": self.startup_wait_s,
            "wait_time_s": self.wait_time_s,
            "late_ticks": self.late_ticks,
            "max_lateness_s": self.max_lateness_s,
            "wall_time_s": self.wall_time_s,
            "sim_time_s": self.sim_time_s,
            "real_time_factor": rtf,
        }


@dataclass
class NodeResult:
    """One run of the node."""

    cycle: str
    metrics: RunMetrics
    trace: dict[str, np.ndarray]
    operating_points: dict[str, float]
    stats: NodeStats
    bus: dict
    """``stats.as_dict`` plus bus, log and completion details."""
    completed: bool
    error: str | None = None

    @property
    def controller_name(self) -> str:
        """``baseline`` when the plant's own baseline drove every period, else the bus."""
        if self.stats.override_periods == 0:
            return "baseline"
        pid = self.stats.policy_id
        return "bus" if pid is None else f"bus:policy_id=0x{pid:08X}"


def rate_ticks(codec: Codec, name: str, ticks_per_period: int) -> int:
    """Real time: send ``name`` every this many 10 ms ticks (its DBC rate; CCVS1 and EEC3 are
    tied to control-period ticks, see the module doc)."""
    if name == TRIGGER_MESSAGE:
        return ticks_per_period
    cycle_ms = codec[name].layout.cycle_time_ms or 100
    return max(1, round(cycle_ms / (BASE_TICK_S * 1000.0)))


class _Schedule:
    """A sim-time schedule: due at 0, P, 2P, ... (sent in the first period at or after)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.next_s = 0.0

    def due(self, t_s: float) -> bool:
        if t_s + 1e-9 < self.next_s:
            return False
        while self.next_s <= t_s + 1e-9:
            self.next_s += self.period_s
        return True


class PlantNode:
    """The plant on the bus. Build it on an open port, then :meth:`run` once."""

    def __init__(
        self,
        port: CanPort,
        cycle: str | Cycle,
        config: NodeConfig | None = None,
        *,
        grade: GradeProfile | None = None,
        log_writer=None,
        progress: bool = False,
    ) -> None:
        self.config = NodeConfig() if config is None else config
        cfg = self.config
        self.params = PlantParams(control_period_s=cfg.control_period_s)
        self.plant = SingleVehiclePlant(
            cycle, self.params, grade=grade, randomize_lead=cfg.randomize_lead, seed=cfg.seed
        )
        self.codec = Codec.load(folds={"TSC1": cfg.tsc1_fold})
        self.encoder = SensorEncoder(self.codec, self.plant.model.engine_map)
        self._wall0 = time.time()
        self._stamp_base = self._wall0
        self._stamp_count = 0
        self._last_stamp = 0.0
        self.link = BusLink(
            port,
            log_writer,
            stamp=self._lockstep_stamp if not cfg.realtime else time.time,
            restamp_received=not cfg.realtime,
        )
        self.stats = NodeStats(clock=cfg.clock)
        self.progress = progress
        self._ids = self.encoder.frame_ids
        self._timeouts_s = {
            n: (self.codec[n].layout.timeout_ms or 3 * (self.codec[n].layout.cycle_time_ms or 100))
            / 1000.0
            for n in ("TSC1", "XBR", "TC1")
        }
        self._friction_pct = 0
        self._friction_nm = 0.0
        self._eec3 = _Schedule(EEC3_PERIOD_S)
        self._ec1 = _Schedule(EC1_PERIOD_S)
        # Latest command per message: (interpretation, receive time on perf_counter).
        self._cmd: dict[str, tuple] = {}
        self._k = 0
        self._status_period: int | None = None
        self._synced = False
        self._outstanding = 0
        self._trace: dict[str, list] = {name: [] for name in TRACE_FIELDS}
        self._t0: float | None = None
        self._fresh_mask = 0
        self._period_lateness = 0.0
        mode_signal = self.codec["EcoStatus"].layout.signals[
            self.codec["EcoStatus"].index["EcoMode"]
        ]
        self._mode_names = {int(k): str(v) for k, v in (mode_signal.choices or {}).items()}

    # ------------------------------------------------------------------ stamps
    def _lockstep_stamp(self) -> float:
        n = self._stamp_count
        self._stamp_count = n + 1
        span = 0.999 * self.config.control_period_s
        stamp = self._stamp_base + span * (1.0 - math.exp(-n * LOG_STEP_S / span))
        # strictly increasing, also across repeated t = 0 bursts and floods
        stamp = max(stamp, self._last_stamp + 1e-6)
        self._last_stamp = stamp
        return stamp

    def _period_stamp_base(self, t_s: float) -> None:
        base = self._wall0 + t_s
        if base != self._stamp_base:
            self._stamp_base = base
            self._stamp_count = 0

    # ------------------------------------------------------------------ receive
    def _handle(self, msg) -> None:
        """Account for one received frame; remember commands and controller status."""
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return
        if msg.is_remote_frame:
            self.stats.remote_frames += 1
            return
        can_id = msg.arbitration_id
        if msg.is_extended_id and (can_id & 0xFF) in PLANT_ADDRESSES:
            cm = self.codec.lookup(can_id)
            self.stats.foreign_plant_address[cm.name if cm else f"0x{can_id:08X}"] += 1
            return
        d = self.codec.decode(can_id, bytes(msg.data), msg.is_extended_id)
        if d is None:
            return  # counted by the codec (unknown ID, length, checksum, counter)
        name = d.name
        self.stats.received[name] += 1
        if can_id & 0xFF != CONTROLLER_ADDRESS:
            return
        if name == "TSC1":
            self._cmd["TSC1"] = (interpret_tsc1(d), time.perf_counter())
        elif name == "XBR":
            self._cmd["XBR"] = (interpret_xbr(d), time.perf_counter())
        elif name == "TC1":
            self._cmd["TC1"] = (interpret_tc1(d), time.perf_counter())
        elif name == "EcoStatus":
            self._on_status(d)

    def _on_status(self, d) -> None:
        st = self.stats
        st.status_frames += 1
        value = d["EcoMode"]
        st.status_modes[
            "NotAvailable" if value is None else self._mode_names.get(int(value), str(value))
        ] += 1
        pid = d["EcoPolicyId"]
        if pid is not None:
            st.policy_id = int(pid)
        if st.controller_first_period is None:
            st.controller_first_period = self._k
        self._status_period = self._k
        if self._synced:
            if self._outstanding > 0:
                self._outstanding -= 1
            else:
                st.unsolicited_status += 1
                self._synced = False

    def _drain(self) -> None:
        while True:
            msg = self.link.recv(0.0)
            if msg is None:
                return
            self._handle(msg)

    def _receive_until(self, deadline: float, stop=None) -> bool:
        """Receive until ``deadline`` (perf_counter) or until ``stop()`` is true."""
        while True:
            if stop is not None and stop():
                return True
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return stop is not None and stop()
            msg = self.link.recv(remaining)
            if msg is not None:
                self._handle(msg)

    def _present(self) -> bool:
        return self._status_period is not None and self._k - self._status_period <= PRESENCE_PERIODS

    def _wait_quiet(self) -> None:
        """Lockstep resync: wait until no EcoStatus arrives for QUIET_S (at most one command
        timeout), so every answer to an earlier trigger is in."""
        start = time.perf_counter()
        limit = start + self.config.command_timeout_s
        while True:
            seen = self.stats.status_frames
            deadline = min(time.perf_counter() + QUIET_S, limit)
            self._receive_until(deadline, lambda seen=seen: self.stats.status_frames != seen)
            if self.stats.status_frames == seen or time.perf_counter() >= limit:
                break
        self._outstanding = 0
        self._synced = True
        self.stats.resyncs += 1
        self.stats.wait_time_s += time.perf_counter() - start

    # ------------------------------------------------------------------ send
    def _send_message(self, name: str, out: PlantOutputs) -> None:
        enc = self.encoder
        if name == "EEC1":
            data = enc.eec1(out, self._friction_nm)
        elif name == "EEC3":
            self._friction_pct = enc.friction_pct_on_bus(out.nominal_friction_torque_nm)
            self._friction_nm = enc.friction_nm_of_pct(self._friction_pct)
            data = enc.eec3(self._friction_pct)
        elif name == "EcoSwitches":
            after = self.config.eco_enable_after_s
            data = enc.eco_switches(after is not None and out.time_s + 1e-9 >= after)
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

    def _send_burst(self, out: PlantOutputs, due: set[str] | None = None) -> None:
        """The period's burst in contract order (``due`` restricts it; CCVS1 last)."""
        eec3 = self._eec3.due(out.time_s)
        ec1 = self._ec1.due(out.time_s)
        for name in BURST_ORDER:
            if name == "EEC3" and not eec3:
                continue
            if name == "EC1" and not ec1:
                continue
            if due is not None and name not in due and name not in ("EEC3", "EC1"):
                continue
            self._send_message(name, out)

    def _resend_first_burst(self, out: PlantOutputs) -> None:
        """Start-up: the t = 0 burst again (EEC3 and EC1 included), for a late controller."""
        self._eec3 = _Schedule(EEC3_PERIOD_S)
        self._ec1 = _Schedule(EC1_PERIOD_S)
        self._send_burst(out)

    # ------------------------------------------------------------------ step
    def _command(self, out: PlantOutputs, now: float | None):
        """The period's ActuatorCommand from fresh commands (``now`` None: lockstep window)."""
        fresh = {}
        for name in ("TSC1", "XBR", "TC1"):
            entry = self._cmd.get(name)
            if entry is not None and (now is None or now - entry[1] <= self._timeouts_s[name]):
                fresh[name] = entry[0]
        st = self.stats
        tsc1, xbr, tc1 = fresh.get("TSC1"), fresh.get("XBR"), fresh.get("TC1")
        self._fresh_mask = (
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
            friction_nm_bus=self._friction_nm,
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

    def _step(self, out: PlantOutputs, now: float | None) -> PlantOutputs:
        cmd = self._command(out, now)
        if now is None:
            self._cmd.clear()
        out = self.plant.step(cmd)
        self._k += 1
        self.stats.periods += 1
        self._record(out)
        return out

    def _record(self, out: PlantOutputs) -> None:
        tr = self._trace
        row = self.plant.state[0]
        tr["time_s"].append(out.time_s)
        tr["position_m"].append(float(row["position_m"]))
        tr["speed_mps"].append(out.wheel_speed_mps)
        tr["accel_mps2"].append(out.longitudinal_accel_mps2)
        tr["accel_des_mps2"].append(out.accel_des_mps2)
        tr["gear"].append(out.current_gear)
        tr["selected_gear"].append(out.selected_gear)
        tr["engine_speed_rpm"].append(out.engine_speed_rpm)
        tr["engine_torque_nm"].append(out.actual_engine_torque_nm)
        tr["engine_request_nm"].append(out.engine_torque_request_nm)
        tr["brake_torque_nm"].append(out.brake_torque_nm)
        tr["fuel_rate_gps"].append(out.fuel_rate_gps)
        tr["gap_m"].append(out.gap_m)
        tr["torque_overridden"].append(out.torque_overridden)
        tr["brake_overridden"].append(out.brake_overridden)
        tr["gear_requested"].append(out.gear_requested)
        tr["shift_overridden"].append(out.shift_overridden)
        tr["fresh_commands"].append(self._fresh_mask)
        tr["max_lateness_s"].append(self._period_lateness)
        self._period_lateness = 0.0

    def _finished(self) -> bool:
        mp = self.config.max_periods
        return self.plant.done or (mp is not None and self._k >= mp)

    # ------------------------------------------------------------------ start-up
    def _startup(self, out: PlantOutputs) -> int:
        """Repeat the t = 0 burst until a controller answers (within wait_for_controller_s).

        Returns the number of bursts sent (0 when not waiting): one per command timeout in
        lockstep, one per control period in real time. The clock then starts with period 0's
        own burst, so a controller sees the t = 0 state once more than the bursts counted here.
        """
        cfg = self.config
        if cfg.wait_for_controller_s <= 0:
            return 0
        start = time.perf_counter()
        deadline = start + cfg.wait_for_controller_s
        every = cfg.control_period_s if cfg.realtime else cfg.command_timeout_s
        sent = 0
        while self._status_period is None and time.perf_counter() < deadline:
            self._period_stamp_base(0.0)
            self._resend_first_burst(out)
            sent += 1
            self._receive_until(
                min(time.perf_counter() + every, deadline), lambda: self._status_period is not None
            )
        self.stats.startup_bursts = sent
        self.stats.startup_wait_s = time.perf_counter() - start
        return sent

    # ------------------------------------------------------------------ clocks
    def _run_lockstep(self, out: PlantOutputs, bar) -> PlantOutputs:
        """Burst, wait for the controller while it is present, step; as fast as that goes."""
        cfg = self.config
        self._startup(out)
        # period 0 sends EEC3 and EC1 again: a controller that connected in the middle of a
        # start-up burst has missed them, and EC1 would otherwise come only 5 s later
        self._eec3 = _Schedule(EEC3_PERIOD_S)
        self._ec1 = _Schedule(EC1_PERIOD_S)
        # A controller found at start-up is treated like one that appears mid-run: wait until
        # its answers to the start-up bursts are in, then run period 0 with a fresh trigger.
        self._t0 = time.perf_counter()
        while not self._finished():
            self._period_stamp_base(out.time_s)
            self._drain()
            present = self._present()
            if not present:
                self._synced = False
            elif not self._synced:
                self._wait_quiet()
            self._send_burst(out)
            if present:
                self._outstanding += 1
                w0 = time.perf_counter()
                ok = self._receive_until(w0 + cfg.command_timeout_s, lambda: self._outstanding <= 0)
                self.stats.wait_time_s += time.perf_counter() - w0
                if not ok:
                    self.stats.controller_timeouts += 1
                    self._synced = False
            else:
                self._drain()
            out = self._step(out, None)
            if bar is not None and self._k % 100 == 0:
                bar.update(100)
        return out

    def _run_realtime(self, out: PlantOutputs, bar) -> PlantOutputs:
        """Tick every 10 ms on the wall clock; step on control-period ticks, then send."""
        cfg = self.config
        tpp = round(cfg.control_period_s / BASE_TICK_S)
        every = {name: rate_ticks(self.codec, name, tpp) for name in BURST_ORDER}
        self._startup(out)
        # period 0 sends EEC3 and EC1 again: a controller that connected in the middle of a
        # start-up burst has missed them, and EC1 would otherwise come only 5 s later
        self._eec3 = _Schedule(EEC3_PERIOD_S)
        self._ec1 = _Schedule(EC1_PERIOD_S)
        t0, tick = time.perf_counter(), 0  # tick 0 sends the t = 0 burst (again)
        self._t0 = t0
        while True:
            due_t = t0 + tick * BASE_TICK_S
            self._receive_until(due_t)
            now = time.perf_counter()
            late = now - due_t
            if late > BASE_TICK_S:
                self.stats.late_ticks += 1
            self.stats.max_lateness_s = max(self.stats.max_lateness_s, late)
            self._period_lateness = max(self._period_lateness, late)
            period_tick = tick % tpp == 0
            if period_tick and tick > 0:
                self._drain()
                out = self._step(out, time.perf_counter())
                if bar is not None and self._k % 100 == 0:
                    bar.update(100)
                if self._finished():
                    break
            names = {n for n, e in every.items() if tick % e == 0}
            if period_tick:
                names.add(TRIGGER_MESSAGE)
                self._send_burst(out, names)
            else:
                names.discard(TRIGGER_MESSAGE)
                for name in BURST_ORDER:
                    if name in names and name not in ("EEC3", "EC1", TRIGGER_MESSAGE):
                        self._send_message(name, out)
            tick += 1
        return out

    # ------------------------------------------------------------------ run
    def _warm_up(self) -> None:
        """Step a scratch copy of the plant once, so the compiled kernels are loaded before the
        clock starts (the first step costs ~0.1 s, a whole real-time period)."""
        scratch = SingleVehiclePlant(self.plant.cycle, self.params, grade=self.plant.model.grade)
        scratch.reset(0)
        scratch.step(ActuatorCommand(0.0, -0.1, GearRequest.HOLD))

    def run(self) -> NodeResult:
        """Drive the cycle on the bus; never raises for bus failures (see ``error``)."""
        self._warm_up()
        out = self.plant.reset(self.config.seed)
        error: str | None = None
        completed = False
        bar = None
        if self.progress:
            from tqdm import tqdm

            total = self.plant.model.num_steps
            if self.config.max_periods is not None:
                total = min(total, self.config.max_periods)
            bar = tqdm(total=total, unit="period", desc=f"plant {self.config.clock}", leave=False)
        gc.collect()
        gc.freeze()  # everything built so far is permanent: short collector pauses in the loop
        try:
            if self.config.realtime:
                self._run_realtime(out, bar)
            else:
                self._run_lockstep(out, bar)
            completed = self.plant.done
        except BusError as exc:
            error = str(exc)
        except KeyboardInterrupt:
            error = "interrupted"
        finally:
            if self._t0 is not None:
                self.stats.wall_time_s = time.perf_counter() - self._t0
            gc.unfreeze()
            if bar is not None:
                bar.close()
            self.link.close()
        return self._result(completed, error)

    def _result(self, completed: bool, error: str | None) -> NodeResult:
        st = self.stats
        st.sim_time_s = self._k * self.config.control_period_s
        trace = {k: np.asarray(v, dtype=np.float64) for k, v in self._trace.items()}
        ops = (
            operating_points(
                trace["engine_speed_rpm"],
                trace["engine_torque_nm"],
                trace["fuel_rate_gps"],
                self.plant.model.engine_map,
            )
            if self._k > 0
            else {}
        )
        bus = st.as_dict(self.codec)
        port = self.link.port
        bus.update(
            {
                "interface": port.config.describe(),
                "completed": completed,
                "error": error,
                "frames_sent": self.link.frames_sent,
                "frames_received": self.link.frames_received,
                "frames_logged": self.link.frames_logged,
            }
        )
        return NodeResult(
            cycle=self.plant.cycle.name,
            metrics=self.plant.metrics(),
            trace=trace,
            operating_points=ops,
            stats=st,
            bus=bus,
            completed=completed,
            error=error,
        )


# ---------------------------------------------------------------------------- reporting
def result_to_json(result: NodeResult, control_period_s: float) -> dict:
    """The ``evaluate`` JSON shape plus the "bus" section (non-finite numbers → null)."""
    entry = result.metrics.to_json_dict()
    entry["wall_time_s"] = result.stats.wall_time_s
    entry["operating_points"] = {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v)
        for k, v in result.operating_points.items()
    }
    missing = [k for k in JSON_KEYS if k not in entry]
    if missing:
        raise AssertionError(f"metrics lack {missing}")
    return {
        "controller": result.controller_name,
        "control_period_s": control_period_s,
        "cycles": {result.cycle: entry},
        "bus": _finite(result.bus),
    }


def _finite(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def format_summary(result: NodeResult) -> str:
    """The evaluate table for the cycle plus what happened on the bus."""
    from plant_sim.evaluate import format_table
    from plant_sim.rollout import RunResult

    run = RunResult(
        cycle=result.cycle,
        controller=result.controller_name,
        metrics=result.metrics,
        trace=None,
        wall_time_s=result.stats.wall_time_s,
    )
    b = result.bus
    ctl = b["controller"]
    rej = b["rejected"]
    n_rej = (
        sum(rej["unknown_ids"].values())
        + sum(rej["bad_length"].values())
        + sum(rej["bad_checksum"].values())
        + sum(rej["bad_counter"].values())
        + sum(rej["foreign_plant_address"].values())
        + rej["error_frames"]
        + rej["remote_frames"]
    )
    rtf = b["real_time_factor"]
    lines = [
        format_table(result.controller_name, [run]),
        "",
        f"bus {b['interface']} ({b['clock']}): {b['frames_sent']} frames sent, "
        f"{b['frames_received']} received, {n_rej} rejected",
        f"periods {b['periods']}: override {b['override_periods']}, passive "
        f"{b['passive_periods']}, fallback (plant baseline) {b['fallback_periods']}",
        "controller: "
        + (
            f"seen from period {ctl['first_period']}, {ctl['status_frames']} EcoStatus "
            f"{ctl['modes']}, policy {ctl['policy_id']}, timeouts {ctl['timeouts']}, "
            f"resyncs {ctl['resyncs']}"
            if ctl["seen"]
            else "none seen (the plant ran its own baseline)"
        ),
        f"wall {b['wall_time_s']:.2f} s for {b['sim_time_s']:.1f} s simulated"
        + (f" = {rtf:.1f}x real time" if rtf else "")
        + (f", waited {b['wait_time_s']:.2f} s for the controller" if ctl["seen"] else "")
        + (f", {b['late_ticks']} late ticks" if b["clock"] == "realtime" else ""),
    ]
    if n_rej:
        details = {k: v for k, v in rej.items() if v}
        lines.append(f"rejected frames: {details}")
    if result.error is not None:
        lines.append(f"run INCOMPLETE after {b['periods']} periods: {result.error}")
    elif not result.completed:
        lines.append(f"stopped after {b['periods']} periods (--max-periods)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    """The ``plant`` argument parser."""
    p = argparse.ArgumentParser(
        prog="ecoshift plant",
        description="Run the simulated truck as a CAN node: send the sensor frames, apply the "
        "controller's TSC1/XBR/TC1 (docs/closed_loop.md), report the drive's metrics.",
    )
    add_bus_arguments(p)
    p.add_argument(
        "--cycle",
        default="ftp_hudds",
        metavar="NAME_OR_CSV",
        help=f"shipped cycle or a time_s,speed_mps CSV (default: ftp_hudds). "
        f"Shipped: {', '.join(shipped_cycle_names())}",
    )
    p.add_argument("--realtime", action="store_true", help="follow the wall clock (HIL)")
    p.add_argument(
        "--log", type=Path, metavar="FILE", help="log every frame (.blf/.asc/.log/... by suffix)"
    )
    p.add_argument("--json", type=Path, metavar="OUT.json", help="write the run's metrics here")
    p.add_argument("--trace", type=Path, metavar="OUT.npz", help="write the per-period trace")
    p.add_argument("--seed", type=int, default=None, help="lead randomisation seed")
    p.add_argument(
        "--randomize-lead", action="store_true", help="randomise the lead's speed every 60 s"
    )
    p.add_argument(
        "--grade", type=Path, metavar="CSV", help="road grade profile (position_m,grade_pct)"
    )
    p.add_argument(
        "--wait-for-controller",
        type=float,
        default=0.0,
        metavar="S",
        help="at start-up, wait up to S seconds for a controller to answer (default: 0)",
    )
    p.add_argument(
        "--command-timeout",
        type=float,
        default=NodeConfig.command_timeout_s,
        metavar="S",
        help="lockstep: longest wait for a period's EcoStatus (default: %(default)s s)",
    )
    p.add_argument(
        "--tsc1-fold",
        choices=sorted(FOLDS),
        default="da2018",
        help="TSC1 checksum fold (default: %(default)s)",
    )
    p.add_argument(
        "--eco-enable-after",
        type=float,
        default=1.5,
        metavar="S",
        help="sim time when the driver switches eco-assist on (default: %(default)s s)",
    )
    p.add_argument(
        "--eco-switch-off", action="store_true", help="keep the eco-assist switch off all run"
    )
    p.add_argument(
        "--control-period",
        type=float,
        default=PlantParams().control_period_s,
        metavar="S",
        help="control period (default: %(default)s s)",
    )
    p.add_argument("--max-periods", type=int, metavar="N", help="stop after N control periods")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _write_outputs(args, result: NodeResult, control_period_s: float) -> list[str]:
    written = []
    if args.json:
        doc = result_to_json(result, control_period_s)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        written.append(str(args.json))
    if args.trace:
        args.trace.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.trace, **result.trace)
        written.append(str(args.trace))
    if args.log:
        written.append(str(args.log))
    return written


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift plant``; returns the exit code."""
    args = build_parser().parse_args(argv)
    prog = "ecoshift plant"
    try:
        config = NodeConfig(
            realtime=args.realtime,
            control_period_s=args.control_period,
            command_timeout_s=args.command_timeout,
            wait_for_controller_s=args.wait_for_controller,
            seed=args.seed,
            randomize_lead=args.randomize_lead,
            eco_enable_after_s=None if args.eco_switch_off else args.eco_enable_after,
            max_periods=args.max_periods,
            tsc1_fold=args.tsc1_fold,
        )
        cycle = load_cycle(args.cycle)
        grade = load_grade_profile(args.grade) if args.grade else None
        PlantParams(control_period_s=args.control_period)
    except (CycleError, GradeProfileError, NodeConfigError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    writer = None
    try:
        if args.log:
            writer = open_log_writer(args.log)
        port = open_bus(
            args.interface,
            args.channel,
            args.bitrate,
            # With --log the node sees everything on the bus; otherwise only frames from the
            # controller and frames claiming the plant's own addresses (both counted).
            can_filters=None
            if args.log
            else [
                {"can_id": sa, "can_mask": 0xFF, "extended": True}
                for sa in sorted({CONTROLLER_ADDRESS, *PLANT_ADDRESSES})
            ],
        )
    except LogFileError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except BusUnavailableError as exc:
        if writer is not None:
            writer.stop()
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    print(f"{prog}: bus {port.config.describe()}, cycle {cycle.name} ({cycle.duration_s:.0f} s), "
          f"{config.clock}", flush=True)  # fmt: skip
    try:
        node = PlantNode(
            port,
            cycle,
            config,
            grade=grade,
            log_writer=writer,
            progress=not args.no_progress and sys.stderr.isatty(),
        )
        result = node.run()
    finally:
        port.shutdown()
    print(format_summary(result))
    written = _write_outputs(args, result, config.control_period_s)
    if written:
        print(f"wrote {', '.join(written)}")
    if result.error == "interrupted":
        return 130
    if result.error is not None:
        print(
            f"{prog}: bus failed after {result.stats.periods} periods "
            f"({result.stats.sim_time_s:.1f} s simulated): {result.error}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
