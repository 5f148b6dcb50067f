"""One control cycle: readings → observation → policy → actuation split → supervisor → command.

This is the controller's decision chain, with no bus and no clock, so the CAN process
(``controller/run.py``) and the in-process evaluation of a policy file (``ecoshift evaluate
--controller P.onnx``) run exactly the same code; only where the readings come from differs
(decoded frames vs the simulator's outputs).

Conventions:
- The observation is the paper's s = [V_e, A_e, A_des, n_g]: CCVS1 wheel speed (km/h → m/s),
  ACCS longitudinal acceleration, A_des reconstructed from EEC2/EBC1 pedals
  (``controller.pedals``), ETC2 selected gear (the target while a shift is in process).
- Engine torques on the bus are *indicated* % of the reference torque (EC1 SPN 544):
  indicated = net + nominal friction (EEC3 SPN 514). The policy's wheel torque is split into a
  net engine torque and a service-brake part (``controller.actuation``) and the engine part is
  sent as indicated %.
- A value that is not available keeps its last good value for the policy's input (the
  supervisor, which sees the real status and age, decides whether to hand back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from controller import supervisor as sv
from controller.actuation import wheel_torque_to_actuators_one
from controller.engine_map import EngineMap, load_engine_map
from controller.pedals import PedalMap, pedals_to_accel_one
from controller.policy import OnnxPolicy, PolicyAction
from controller.policy_api import VehicleSignals
from controller.vehicle_spec import VehicleSpec

Reading = sv.Reading
VALID = sv.SignalStatus.VALID


def paper_limits(**overrides) -> sv.Limits:
    """Supervisor limits for running the paper's policies on the whole cycle.

    Part B's defaults hand back on every brake application and below 20 km/h, which would leave
    the policy a small part of an urban cycle; in the paper the agent drives the whole cycle and
    the brake pedal is the driver's *demand* (A_des), served by the controller through XBR. So:
    braking does not hand back, ACTIVE from standstill to 130 km/h, and shift interlocks sized
    to the gearbox (0.5 s shifts): 1 s dwell, the full [idle, governed] speed window. Every other
    check of the supervisor stays as documented in docs/safety.md.
    """
    base = dict(
        brake_hands_back=False,
        active_speed_min_kph=0.0,
        active_speed_max_kph=130.0,
        shift_dwell_s=1.0,
        shift_rpm_margin_rpm=0.0,
        authority_up_pct=60.0,
        authority_down_pct=100.0,
        rate_away_pct_per_s=400.0,
        rate_toward_pct_per_s=800.0,
        rt_max_delta_pct=100.0,
        xbr_max_accel_pedal_pct=0.0,
    )
    base.update(overrides)
    return sv.Limits(**base)


@dataclass(frozen=True)
class Readings:
    """The decoded vehicle state at one control cycle (ages in s on the control clock)."""

    now_s: float
    vehicle_speed_kph: Reading
    accel_mps2: Reading
    accel_pedal_pct: Reading
    brake_pedal_pct: Reading
    brake_switch: Reading
    engine_speed_rpm: Reading
    driver_demand_pct: Reading
    actual_torque_pct: Reading
    friction_pct: Reading
    current_gear: Reading
    selected_gear: Reading
    shift_in_process: Reading
    output_shaft_speed_rpm: Reading
    driveline_engaged: Reading
    clutch_slip_pct: Reading
    grade_rad: Reading
    reference_torque_nm: float | None
    eco_enable: bool
    max_available_pct: Reading | None = None
    frame_health: dict = field(default_factory=dict)
    foreign_sa_frame: bool = False
    send_failed: bool = False
    bus_lost: bool = False
    loop_overrun: bool = False


class Drive(NamedTuple):
    """The drivetrain state one cycle's observation found (for the actuation split)."""

    gear: int
    """Current gear, last good, rounded into 1..num_gears."""
    shifting: bool
    clutch_engaged: bool
    """Driveline engaged, no clutch slip and no shift in process."""


@dataclass(frozen=True)
class CycleResult:
    command: sv.Command
    reason: str
    mode_changed: bool
    obs: np.ndarray  # [4]
    gear_mask: np.ndarray  # [3] bool
    action: PolicyAction | None
    proposal: sv.PolicyProposal | None
    inputs: sv.SupervisorInputs | None = None
    """What the supervisor judged this cycle (the envelope check reuses it)."""


class BaselinePolicy:
    """The paper's baseline (direct torque, fuel-optimal shift) behind the same interface."""

    name = "baseline"
    explore = False
    policy_id = 0

    def __init__(self, spec: VehicleSpec | None = None, engine_map: EngineMap | None = None):
        from controller.baseline import BaselineController

        self.spec = spec or VehicleSpec()
        self.engine_map = engine_map or load_engine_map()
        self._ctrl = BaselineController(spec=self.spec, engine_map=self.engine_map)
        self.control_period_s = 0.1

    def act_full(
        self, obs: np.ndarray, gear_mask: np.ndarray, signals: VehicleSignals
    ) -> PolicyAction:
        torque, gear = self._ctrl.act(obs, gear_mask, signals)
        n = len(torque)
        probs = np.zeros((n, 3))
        probs[np.arange(n), np.asarray(gear, np.int64) + 1] = 1.0
        zeros = np.zeros(n)
        return PolicyAction(
            torque_norm=zeros,
            wheel_torque_nm=np.asarray(torque, np.float64),
            gear_cmd=np.asarray(gear, np.int8),
            torque_mean=zeros,
            torque_std=zeros,
            gear_probs=probs,
            log_prob=zeros,
            log_prob_gear=zeros,
        )


def _val(r: Reading | None, last: float) -> float:
    if r is None or r.status is not VALID or not math.isfinite(r.value):
        return last
    return float(r.value)


class ControlPipeline:
    """Holds the supervisor state and the last good inputs between cycles."""

    def __init__(
        self,
        policy,
        limits: sv.Limits | None = None,
        spec: VehicleSpec | None = None,
        engine_map: EngineMap | None = None,
        pedals: PedalMap | None = None,
        model_verified: bool = True,
    ):
        self.policy = policy
        self.limits = limits or paper_limits()
        self.spec = spec or VehicleSpec()
        self.engine_map = engine_map or load_engine_map()
        self.pedals = pedals or PedalMap()
        self.model_verified = model_verified
        self.state = sv.initial_state()
        self.seq = 0
        self.cycles = 0
        """Control cycles run so far (the gear decision clock)."""
        self.gear_decision_steps = int(getattr(policy, "gear_decision_steps", 1))
        """The policy's gear decision period in control cycles (its metadata; 1 = every cycle)."""
        self._last = {"v": 0.0, "a": 0.0, "acc": 0.0, "brk": 0.0, "gear": 1.0, "cur": 1.0}
        self._last.update({"rpm": 600.0, "grade": 0.0, "fric": 0.0})

    @staticmethod
    def for_policy_file(
        path, explore: bool = False, seed: int = 0, runtime: str = "onnxruntime", **kw
    ) -> ControlPipeline:
        """The pipeline for a policy file; ``runtime`` "c"/"c-int8" runs the generated C."""
        if runtime == "onnxruntime":
            return ControlPipeline(OnnxPolicy(path, explore=explore, seed=seed), **kw)
        from controller.c_runtime import open_policy

        return ControlPipeline(open_policy(path, runtime, explore=explore, seed=seed), **kw)

    def observe(self, r: Readings) -> tuple[np.ndarray, np.ndarray, Drive]:
        """The policy's inputs from the readings (last good value where one is missing).

        One vehicle in plain floats: the batch functions (pedals, shift feasibility) have
        one-vehicle twins with the same arithmetic, since numpy's per-call cost on 1-element
        arrays was most of a cycle's time.
        """
        last = self._last
        last["v"] = v = _val(r.vehicle_speed_kph, last["v"] * 3.6) / 3.6
        last["a"] = _val(r.accel_mps2, last["a"])
        last["acc"] = _val(r.accel_pedal_pct, last["acc"])
        last["brk"] = _val(r.brake_pedal_pct, last["brk"])
        last["gear"] = _val(r.selected_gear, last["gear"])
        last["cur"] = _val(r.current_gear, last["cur"])
        last["rpm"] = _val(r.engine_speed_rpm, last["rpm"])
        last["grade"] = _val(r.grade_rad, last["grade"])
        p = self.pedals
        a_des = pedals_to_accel_one(
            last["acc"], last["brk"], p.accel_full_scale_mps2, p.brake_full_scale_mps2
        )
        obs = np.array([[v, last["a"], a_des, last["gear"]]])
        shifting = _val(r.shift_in_process, 0.0) >= 1.0
        engaged = _val(r.driveline_engaged, 1.0) >= 1.0 and _val(r.clutch_slip_pct, 0.0) <= 0.0
        dt = self.spec.drivetrain
        gear = min(max(round(last["cur"]), 1), dt.num_gears)
        down, up = dt.feasible_shift_one(v, gear, shifting)
        if self.cycles % self.gear_decision_steps:
            down = up = False  # not one of the policy's gear decision cycles: hold only
        mask = np.array([[down, True, up]])
        return obs, mask, Drive(gear, shifting, engaged and not shifting)

    def signals(self, drive: Drive) -> VehicleSignals:
        """The measured signals beside the observation, as the batch interface has them."""
        return VehicleSignals(
            grade_rad=np.array([self._last["grade"]]),
            engine_speed_rpm=np.array([self._last["rpm"]]),
            shift_in_process=np.array([drive.shifting]),
            clutch_engaged=np.array([drive.clutch_engaged]),
        )

    def propose(
        self, r: Readings, obs, mask, drive: Drive
    ) -> tuple[PolicyAction, sv.PolicyProposal]:
        if isinstance(self.policy, BaselinePolicy):
            action = self.policy.act_full(obs, mask, self.signals(drive))
        else:
            action = self.policy.act_full(obs, mask)
        engine_nm, brake = wheel_torque_to_actuators_one(
            float(action.wheel_torque_nm[0]),
            self._last["v"],
            drive.gear,
            drive.clutch_engaged,
            self.spec,
            self.engine_map,
        )
        ref = r.reference_torque_nm
        self._last["fric"] = _val(r.friction_pct, self._last["fric"])
        friction_nm = self._last["fric"] / 100.0 * ref if ref else math.nan
        pct = sv.torque_nm_to_pct(engine_nm + friction_nm, ref or math.nan)
        # Saturate to what the frames can carry (TSC1 -125..125 %, XBR down to -15.687 m/s^2),
        # as the conversion of any request beyond the actuators would; NaN stays NaN, and
        # the supervisor judges it.
        pct = min(max(pct, sv.TORQUE_RANGE_PCT[0]), sv.TORQUE_RANGE_PCT[1]) if pct == pct else pct
        brake = min(max(brake, sv.XBR_MIN_MPS2), 0.0) if brake == brake else brake
        self.seq += 1
        proposal = sv.PolicyProposal(
            engine_torque_pct=pct,
            brake_accel_mps2=brake,
            gear_cmd=float(action.gear_cmd[0]),
            seq=self.seq,
            timestamp_s=r.now_s,
        )
        return action, proposal

    def cycle(self, r: Readings, run_policy: bool = True) -> CycleResult:
        obs, mask, drive = self.observe(r)
        self.cycles += 1
        action = proposal = None
        # Without EC1's reference torque no torque request can be expressed: no proposal, so
        # the supervisor stays (or goes) passive for this cycle instead of judging a NaN.
        if run_policy and self.model_verified and r.reference_torque_nm:
            action, proposal = self.propose(r, obs, mask, drive)
        inputs = self.supervisor_inputs(r)
        prev_mode = self.state.mode
        self.state, command, reason = sv.step(self.state, inputs, proposal, self.limits)
        return CycleResult(
            command,
            reason,
            command.mode is not prev_mode,
            obs[0],
            mask[0],
            action,
            proposal,
            inputs,
        )

    def tick(self, r: Readings) -> sv.Command:
        """A supervisor call between policy cycles (10 ms TSC1 ticks): same proposal, new ages."""
        self.state, command, _ = sv.step(self.state, self.supervisor_inputs(r), None, self.limits)
        return command

    def supervisor_inputs(self, r: Readings) -> sv.SupervisorInputs:
        return sv.SupervisorInputs(
            now_s=r.now_s,
            driver_demand_pct=r.driver_demand_pct,
            actual_torque_pct=r.actual_torque_pct,
            engine_speed_rpm=r.engine_speed_rpm,
            vehicle_speed_kph=r.vehicle_speed_kph,
            accel_pedal_pct=r.accel_pedal_pct,
            brake_pedal_pct=r.brake_pedal_pct,
            brake_switch=r.brake_switch,
            current_gear=r.current_gear,
            shift_in_process=r.shift_in_process,
            output_shaft_speed_rpm=r.output_shaft_speed_rpm,
            eco_enable=r.eco_enable,
            model_verified=self.model_verified,
            max_available_pct=r.max_available_pct,
            frame_health=r.frame_health,
            send_failed=r.send_failed,
            bus_lost=r.bus_lost,
            foreign_sa_frame=r.foreign_sa_frame,
            loop_overrun=r.loop_overrun,
        )
