"""The plant node's loop: the two clocks (lockstep and real time), start-up and synchronisation
with the controller, one physics step per control period, and the per-period trace.

The frames are :mod:`plant_sim.node_frames`, the schedule :mod:`plant_sim.schedule`, the
report :mod:`plant_sim.node_report`; the CLI is :mod:`plant_sim.can_node` (whose docstring
describes both clocks).
"""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass

import numpy as np

from controller.bus import BusError, CanPort
from controller.codec import Codec
from controller.j1939 import FOLDS
from plant_sim.bus_link import BusLink
from plant_sim.cycles import Cycle
from plant_sim.eco_switch import EcoSwitchDriver
from plant_sim.frames import BURST_ORDER, TRIGGER_MESSAGE, SensorEncoder
from plant_sim.metrics import operating_points
from plant_sim.node_frames import NodeFrames
from plant_sim.node_report import TRACE_FIELDS, NodeResult, NodeStats
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile
from plant_sim.schedule import BASE_TICK_S, rate_ticks
from plant_sim.vehicle import ActuatorCommand, GearRequest, PlantOutputs, SingleVehiclePlant

#: Lockstep: how long the bus must stay free of EcoStatus before the plant (re)synchronises

#: Lockstep: how long the bus must stay free of EcoStatus before the plant (re)synchronises
#: with a controller (after a timeout, or when one appears mid-run).
QUIET_S = 0.05
#: A controller is present while an EcoStatus arrived within this many periods.
PRESENCE_PERIODS = 3
#: Lockstep log stamps: frames of one period are spaced by this (then compressed so they
#: never reach the next period).
LOG_STEP_S = 1e-5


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
    eco_repress_after_s: float | None = None
    """Driver behaviour: press the eco switch again once its lamp (EcoStatus ACTIVE) has been
    out this long in sim time (``plant_sim.eco_switch``); None: press once, never again."""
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
        if self.eco_repress_after_s is not None and not self.eco_repress_after_s > 0.3:
            raise NodeConfigError(
                f"eco_repress_after_s must be > 0.3 s (one press) or None, "
                f"got {self.eco_repress_after_s!r}"
            )
        if self.max_periods is not None and self.max_periods < 1:
            raise NodeConfigError(f"max_periods must be >= 1, got {self.max_periods!r}")
        if self.tsc1_fold not in FOLDS:
            raise NodeConfigError(f"tsc1_fold must be one of {list(FOLDS)}, got {self.tsc1_fold!r}")

    @property
    def clock(self) -> str:
        return "realtime" if self.realtime else "lockstep"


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
        verifier=None,
    ) -> None:
        self.config = NodeConfig() if config is None else config
        self.verifier = verifier
        """A ``controller.secoc.Verifier`` (``--key``): see :class:`NodeFrames`."""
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
        self.eco = EcoSwitchDriver(cfg.eco_enable_after_s, cfg.eco_repress_after_s)
        self.frames = NodeFrames(
            self.codec, self.encoder, self.link, self.stats, self.eco, verifier
        )
        self.progress = progress
        self._k = 0
        self._status_period: int | None = None
        self._synced = False
        self._outstanding = 0
        self._trace: dict[str, list] = {name: [] for name in TRACE_FIELDS}
        self._t0: float | None = None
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
        """Account for one received frame (the frames keep the commands); follow the
        controller's EcoStatus."""
        status = self.frames.receive(msg)
        if status is not None:
            self._on_status(status)

    def _on_status(self, d) -> None:
        st = self.stats
        st.status_frames += 1
        value = d["EcoMode"]
        self.eco.lamp(value is not None and self._mode_names.get(int(value)) == "Active")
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

    # ------------------------------------------------------------------ step
    def _step(self, out: PlantOutputs, now: float | None) -> PlantOutputs:
        cmd = self.frames.actuator_command(out, now)
        if now is None:
            self.frames.commands.clear()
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
        tr["fresh_commands"].append(self.frames.fresh_mask)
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
        In lockstep the bursts carry no trigger: the controller announces itself (EcoStatus,
        PASSIVE) until its first trigger, so it runs exactly one cycle per plant period however
        its start-up and ours interleave, and two runs of one drive are the same run.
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
            self.frames.resend_first_burst(out, trigger=False)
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
        self.frames.restart_schedule()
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
            self.frames.send_burst(out)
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
        self.frames.restart_schedule()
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
                self.frames.send_burst(out, names)
            else:
                names.discard(TRIGGER_MESSAGE)
                for name in BURST_ORDER:
                    if name in names and name not in ("EEC3", "EC1", TRIGGER_MESSAGE):
                        self.frames.send_message(name, out)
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
                "auth": None if self.verifier is None else self.verifier.stats.as_dict(),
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
