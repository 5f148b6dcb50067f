"""CAN logs -> transitions (s, a, mu(a|s), r, s', terminal/truncated) for offline learning.

Pure numpy (no torch). Logs are read and decoded by the project's decoder
(``canlog``: python-can's formats, J1939 not-available values as missing, BAM
reassembled, bad records and unknown IDs counted), then aligned to control periods:

* **Periods.** Every CCVS1 (the plant's trigger frame, ``docs/closed_loop.md``) starts control
  period k at time t_k. The state s_k is the latest value of every plant message at or before
  t_k; the commands of period k are the last TSC1 / XBR / TC1 / behaviour frames after t_k up to
  the controller's first EcoStatus after t_k ("this cycle's commands are complete", which is
  where a lockstep plant applies them), or up to t_{k+1} when no EcoStatus came.
* **Freshness.** Each message of the sensor burst (EEC1, EEC2, EBC1, ETC1, ETC2, LFE1, ACCS) must
  have a frame in (t_{k-1}, t_k] and be younger than its DBC ``EcoTimeoutMs``; EEC3 and EC1
  (sent every 250 ms / 5 s) only the timeout. Order-based checks also hold for recordings with
  wall-clock receive stamps (python-can's ``can.logger`` on a lockstep run), whose timestamps say
  nothing about simulated time.
* **Splits.** A segment (one replay episode, cut as *truncated*) ends at a gap (trigger interval
  above ``gap_factor`` x period), a missing trigger (two ETC2 bursts between triggers), a
  dropped transition, or the end of a file. Nothing on the bus says a drive *terminated* (a
  collision is a simulator fact), so log episodes are only ever truncated.
* **Action.** Periods without a TSC1 in torque-control mode (a passive or silent controller:
  the engine followed the driver) are dropped. The *applied* action is rebuilt from the
  commands: wheel torque = engine part of TSC1 (indicated % of the EC1 reference torque minus
  the EEC3 friction the plant converts with) through the gear's ratio and driveline
  efficiency, plus the XBR brake part (nominal mass), divided by the policy's torque scale;
  the gear command from TC1 (up / down / hold), else from the selected-gear change. With
  behaviour frames (EcoBhvTorque + EcoBhvGear of an exploring ONNX controller) whose action
  matches the applied one, the logged action and its behaviour log-probabilities are used.
  Where the supervisor changed the action, or there are no behaviour frames (baseline,
  foreign controller, human driver), mu is unknown: see :data:`MU_SOURCES` and
  ``training.offline``.
* **Reward** eq. (7), recomputed from logged signals only (:func:`period_reward`): A_des from
  the pedals (EEC2/EBC1), A_e,t+1 from ACCS, fuel from LFE1 (L/h -> g/s with the diesel density),
  the selected gear from ETC2, the power reserve from EEC1 speed and net torque with the vehicle
  spec's full-load curve (0 while ETC1 says a shift is in process).

Every transition that is not kept is counted with its reason (:class:`QualityReport`).
"""

from __future__ import annotations

import hashlib
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.actuation import engine_to_wheel_torque, xbr_accel_to_brake_torque
from controller.engine_map import DIESEL_DENSITY_KG_PER_L, EngineMap, load_engine_map
from controller.pedals import PedalMap
from controller.vehicle_spec import VehicleSpec
from plant_sim.reward import RewardConfig, reward
from training.replay import Transitions

__all__ = [
    "DIRAC_LOG_DENSITY",
    "MU_SOURCES",
    "AlignConfig",
    "LogSegment",
    "LogTransitions",
    "QualityReport",
    "RewardModel",
    "period_reward",
    "sha256_of",
    "transitions_from_log",
    "transitions_from_logs",
]

DIRAC_LOG_DENSITY = 30.0
"""log mu of a deterministic (or unknown, treated as deterministic) behaviour's torque; the same
value the simulator trainer's warm start uses (``training.warmstart``): pi/mu ~ 0, so Retrace's
trace is cut and the row gets the 1-step expected-SARSA target (mpo_notes Sec. 5 c)."""

MU_SOURCES = ("logged", "dirac", "bc")
"""Where a row's behaviour log-probability comes from: the behaviour frames, a Dirac (1-step
targets), or a behaviour-cloned estimate mu-hat (filled in by ``training.offline``)."""

TRIGGER = "CCVS1"
BURST = ("EEC1", "EEC2", "EBC1", "ETC1", "ETC2", "LFE1", "ACCS")
SLOW = ("EEC3", "EC1")
COMMANDS = ("TSC1", "XBR", "TC1", "EcoBhvTorque", "EcoBhvGear")
_TC1_GEAR = {0xF7: 0, 0xFD: 1, 0xF9: 2}  # raw Downshift1, HoldCurrentGear, Upshift1 -> index
_TC1_OFFSET = -125.0  # SPN 525: physical = raw - 125
_RAD_S_TO_RPM = 30.0 / math.pi


def sha256_of(path: str | Path) -> str:
    """Hex SHA-256 of a file (logs, policies and manifests are named by it)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class AlignConfig:
    """How frames are cut into control periods."""

    control_period_s: float = 0.1
    """Control period T (the plant's and the policy's, ``docs/closed_loop.md``)."""
    gap_factor: float = 3.0
    """A trigger interval above gap_factor x T is a gap (CCVS1's timeout is 3 periods)."""
    action_match_tol: float = 2.5e-3
    """Largest |applied - logged| normalised torque for the behaviour frame to describe the
    applied action (TSC1 0.125 % and XBR quantisation are ~1e-3 in first gear)."""
    gear_decision_steps: int = 1
    """Gear decision period k of the policy to be trained: the stored gear masks allow shifts
    only in periods whose number (time since the log's first trigger / T: the plant's step
    count, which the env's and the in-process chain's decision clocks follow) is a multiple of
    k. The logged actions are kept whatever they are (a logger
    with another period shifted elsewhere: the learner's pi gives them 0, their traces cut)."""

    def __post_init__(self) -> None:
        if not (self.control_period_s > 0):
            raise ValueError(f"AlignConfig.control_period_s={self.control_period_s!r} must be > 0")
        if not (self.gap_factor > 1):
            raise ValueError(f"AlignConfig.gap_factor={self.gap_factor!r} must be > 1")
        if not (self.action_match_tol > 0):
            raise ValueError(f"AlignConfig.action_match_tol={self.action_match_tol!r} must be > 0")
        k = self.gear_decision_steps
        if not (isinstance(k, int) and k >= 1):
            raise ValueError(f"AlignConfig.gear_decision_steps={k!r} must be an int >= 1")


@dataclass(frozen=True)
class RewardModel:
    """Vehicle spec + engine map + eq. (7) weights and normalisers, as the env builds them
    (``plant_sim.model.PlantModel.build``), for recomputing rewards from logged signals."""

    spec: VehicleSpec = field(default_factory=VehicleSpec)
    engine_map: EngineMap = field(default_factory=load_engine_map)
    reward: RewardConfig = field(default_factory=RewardConfig)
    pedals: PedalMap = field(default_factory=PedalMap)

    @property
    def torque_scale_nm(self) -> float:
        """T_t,max: full-load wheel torque in first gear (the policy's torque scale)."""
        if self.reward.wheel_torque_max_nm is not None:
            return float(self.reward.wheel_torque_max_nm)
        dt = self.spec.drivetrain
        return float(
            np.max(self.engine_map.full_load_torque_curve_nm)
            * dt.total_ratios[0]
            * dt.driveline_efficiency
        )

    @property
    def fuel_rate_max_gps(self) -> float:
        r = self.reward.fuel_rate_max_gps
        return float(r if r is not None else self.engine_map.max_fuel_rate_gps)

    @property
    def power_reserve_max_w(self) -> float:
        r = self.reward.power_reserve_max_w
        return float(r if r is not None else self.engine_map.max_power_w())

    def power_reserve_max_at(self, speed_mps: np.ndarray) -> np.ndarray:
        """Best full-load power (W) at road speed over the gears inside the engine's speed
        band, the launch gear at idle below it (numpy twin of
        ``plant_sim.dynamics.power_reserve_max``)."""
        dt = self.spec.drivetrain
        v = np.asarray(speed_mps, np.float64)[:, None]
        n = v / dt.wheel_radius_m * dt.total_ratios[None, :] * _RAD_S_TO_RPM
        inside = (n >= dt.idle_speed_rpm) & (n <= dt.max_speed_rpm)
        power = np.where(inside, self.engine_map.full_load_torque_nm(n) * n / _RAD_S_TO_RPM, 0.0)
        best = power.max(axis=1)
        idle = dt.idle_speed_rpm
        launch = float(self.engine_map.full_load_torque_nm(idle)) * idle / _RAD_S_TO_RPM
        return np.where(best > 0.0, best, launch)

    def power_reserve_at(
        self, engine_speed_rpm: np.ndarray, engine_torque_nm: np.ndarray, shifting: np.ndarray
    ) -> np.ndarray:
        """Power (W) the engine could still add at its operating point; 0 while shifting."""
        n = np.asarray(engine_speed_rpm, np.float64)
        pr = (self.engine_map.full_load_torque_nm(n) - np.maximum(engine_torque_nm, 0.0)) * n
        return np.where(np.asarray(shifting, bool), 0.0, pr / _RAD_S_TO_RPM)


def period_reward(
    model: RewardModel,
    accel_des_mps2: np.ndarray,
    accel_next_mps2: np.ndarray,
    wheel_torque_nm: np.ndarray,
    fuel_rate_next_gps: np.ndarray,
    gear: np.ndarray,
    gear_next: np.ndarray,
    speed_next_mps: np.ndarray,
    engine_speed_next_rpm: np.ndarray,
    engine_torque_next_nm: np.ndarray,
    shifting_next: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (7) per transition from measured quantities; returns (reward, terms [N, 5])."""
    t_max = model.torque_scale_nm
    r, terms = reward(
        accel_des_mps2,
        accel_next_mps2,
        np.clip(wheel_torque_nm, -t_max, t_max),
        fuel_rate_next_gps,
        gear,
        gear_next,
        model.power_reserve_max_at(speed_next_mps),
        model.power_reserve_at(engine_speed_next_rpm, engine_torque_next_nm, shifting_next),
        weights=model.reward.weights,
        accel_error_max_mps2=model.reward.accel_error_max_mps2,
        wheel_torque_max_nm=t_max,
        fuel_rate_max_gps=model.fuel_rate_max_gps,
        power_reserve_max_w=model.power_reserve_max_w,
    )
    return r, np.stack(terms, axis=1)


@dataclass
class QualityReport:
    """What was in the logs and what became of it; every dropped transition has a reason."""

    files: list[dict] = field(default_factory=list)
    frames: int = 0
    decoded: int = 0
    bad_records: int = 0
    unknown_frames: int = 0
    unknown_ids: dict[str, int] = field(default_factory=dict)
    wrong_length: dict[str, int] = field(default_factory=dict)
    triggers: int = 0
    gaps: list[dict] = field(default_factory=list)
    segments: int = 0
    kept: int = 0
    dropped: Counter = field(default_factory=Counter)
    mu: Counter = field(default_factory=Counter)
    supervisor_changed: int = 0
    supervisor_changed_torque: int = 0
    supervisor_changed_gear: int = 0
    gear_from_state: int = 0
    notes: list[str] = field(default_factory=list)

    def merge_decode(self, path: Path, summary) -> None:
        """Add one file's decode summary (``canlog.DecodeSummary``)."""
        self.files.append(
            {"path": str(path), "frames": int(summary.frames), "bad_records": summary.bad_count}
        )
        self.frames += int(summary.frames)
        self.decoded += int(summary.decoded_frames)
        self.bad_records += int(summary.bad_count)
        self.unknown_frames += int(summary.unknown_frames)
        for (ext, cid), cnt in summary.unknown.items():
            key = f"0x{cid:08X}" if ext else f"0x{cid:03X}"
            self.unknown_ids[key] = self.unknown_ids.get(key, 0) + int(cnt)
        for name, m in summary.messages.items():
            wl = getattr(m, "wrong_length", None)
            if wl:
                self.wrong_length[name] = self.wrong_length.get(name, 0) + sum(wl.values())

    def as_dict(self) -> dict:
        return {
            "files": self.files,
            "frames": self.frames,
            "decoded": self.decoded,
            "bad_records": self.bad_records,
            "unknown_frames": self.unknown_frames,
            "unknown_ids": self.unknown_ids,
            "wrong_length": self.wrong_length,
            "triggers": self.triggers,
            "gaps": len(self.gaps),
            "gap_list": self.gaps[:50],
            "segments": self.segments,
            "transitions_kept": self.kept,
            "transitions_dropped": dict(self.dropped),
            "behaviour_mu": dict(self.mu),
            "supervisor_changed_action": self.supervisor_changed,
            "supervisor_changed_torque": self.supervisor_changed_torque,
            "supervisor_changed_gear": self.supervisor_changed_gear,
            "gear_command_from_gear_state": self.gear_from_state,
            "notes": self.notes,
        }

    def render(self) -> str:
        lines = [
            f"logs: {len(self.files)} files, {self.frames} frames, {self.decoded} decoded, "
            f"{self.bad_records} bad records, {self.unknown_frames} frames of "
            f"{len(self.unknown_ids)} unknown IDs"
            + (f" ({', '.join(list(self.unknown_ids)[:6])})" if self.unknown_ids else ""),
        ]
        if self.wrong_length:
            lines.append(f"wrong-length frames: {self.wrong_length}")
        lines.append(
            f"periods: {self.triggers} trigger frames ({TRIGGER}), {len(self.gaps)} gaps, "
            f"{self.segments} segments"
        )
        total = self.kept + sum(self.dropped.values())
        lines.append(f"transitions: {self.kept} kept of {total}")
        for reason, n in self.dropped.most_common():
            lines.append(f"  dropped {n:7d}: {reason}")
        mu = ", ".join(f"{k} {v}" for k, v in self.mu.most_common()) or "none"
        lines.append(
            f"behaviour mu: {mu}; supervisor changed the logged action in "
            f"{self.supervisor_changed} kept rows (torque {self.supervisor_changed_torque}, "
            f"gear {self.supervisor_changed_gear}); gear command taken from the gear state in "
            f"{self.gear_from_state} rows"
        )
        lines.extend(f"note: {n}" for n in self.notes)
        return "\n".join(lines)


@dataclass(frozen=True)
class LogSegment:
    """Consecutive kept transitions of one log (one replay episode, last row truncated)."""

    source: str
    """Log file the segment came from."""
    time_s: np.ndarray
    """[T] trigger timestamps of s_t as in the log."""
    transitions: Transitions
    """The rows for :meth:`training.replay.SequenceReplay.add_trajectory`."""
    mu_source: np.ndarray
    """[T] index into :data:`MU_SOURCES` per row."""
    wheel_torque_nm: np.ndarray
    """[T] applied wheel torque (reward's T_t)."""
    reward_terms: np.ndarray
    """[T, 5] normalised eq. (7) terms."""
    torque_std: np.ndarray
    """[T] logged behaviour std (NaN where no behaviour frame)."""

    def __len__(self) -> int:
        return int(self.time_s.shape[0])


@dataclass(frozen=True)
class LogTransitions:
    segments: list[LogSegment]
    report: QualityReport

    @property
    def num_transitions(self) -> int:
        return sum(len(s) for s in self.segments)

    def concat(self, name: str) -> np.ndarray:
        """One field of every segment's transitions, concatenated."""
        arrs = [getattr(s.transitions, name) for s in self.segments]
        return np.concatenate(arrs) if arrs else np.zeros(0)


# --------------------------------------------------------------------------- alignment


def _timeouts_s(dbc_path: Path) -> dict[str, float]:
    import cantools

    db = cantools.database.load_file(str(dbc_path), strict=False)
    out = {}
    for m in db.messages:
        attr = (m.dbc.attributes if m.dbc else {}).get("EcoTimeoutMs")
        if attr is not None:
            out[m.name] = float(attr.value) / 1000.0
        elif m.cycle_time:
            out[m.name] = 3.0 * m.cycle_time / 1000.0
    return out


class _Latest:
    """Latest frame of one message at or before each trigger."""

    def __init__(self, table, triggers: np.ndarray):
        self.table = table
        ts = table.timestamp_s if table is not None else np.zeros(0)
        self.ts = ts
        self.idx = np.searchsorted(ts, triggers, side="right") - 1
        self.have = self.idx >= 0
        self.safe = np.maximum(self.idx, 0)

    def age(self, triggers: np.ndarray) -> np.ndarray:
        if self.ts.size == 0:
            return np.full(triggers.shape, np.inf)
        return np.where(self.have, triggers - self.ts[self.safe], np.inf)

    def value(self, signal: str) -> np.ndarray:
        if self.table is None or len(self.table) == 0:
            return np.full(self.idx.shape, np.nan)
        v = self.table.as_float(signal)[self.safe]
        return np.where(self.have, v, np.nan)


class _InWindow:
    """Last frame of one message in (start, end] per period."""

    def __init__(self, table, start: np.ndarray, end: np.ndarray):
        self.table = table
        ts = table.timestamp_s if table is not None else np.zeros(0)
        self.idx = np.searchsorted(ts, end, side="right") - 1
        ok = self.idx >= 0
        self.safe = np.maximum(self.idx, 0)
        self.have = ok & (ts[self.safe] > start) if ts.size else np.zeros(start.shape, bool)

    def value(self, signal: str) -> np.ndarray:
        if self.table is None or len(self.table) == 0:
            return np.full(self.idx.shape, np.nan)
        v = self.table.as_float(signal)[self.safe]
        return np.where(self.have, v, np.nan)


def _count_between(table, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    if table is None or len(table) == 0:
        return np.zeros(start.shape, np.int64)
    ts = table.timestamp_s
    return np.searchsorted(ts, end, side="right") - np.searchsorted(ts, start, side="right")


def _sorted_tables(tables: dict) -> dict:
    """Tables in time order (several files or rotated logs can interleave)."""
    out = {}
    for name, t in tables.items():
        ts = t.timestamp_s
        if ts.size > 1 and np.any(np.diff(ts) < 0):
            order = np.argsort(ts, kind="stable")
            cols = {
                k: (v[order], None if ok is None else ok[order]) for k, (v, ok) in t.columns.items()
            }
            t = type(t)(
                name=t.name,
                timestamp_s=ts[order],
                source_address=None if t.source_address is None else t.source_address[order],
                destination_address=None
                if t.destination_address is None
                else t.destination_address[order],
                columns=cols,
                units=t.units,
            )
        out[name] = t
    return out


def transitions_from_log(
    path: str | Path,
    dbc: str | Path | None = None,
    model: RewardModel | None = None,
    align: AlignConfig | None = None,
    report: QualityReport | None = None,
) -> tuple[list[LogSegment], QualityReport]:
    """Decode one log and rebuild its transitions (see the module docstring)."""
    from canlog import DecodeOptions, decode_file
    from controller.layout import default_dbc_path

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"log {path} does not exist")
    dbc_path = Path(dbc) if dbc is not None else Path(default_dbc_path())
    model = model or RewardModel()
    align = align or AlignConfig()
    report = report if report is not None else QualityReport()
    tables, summary = decode_file(path, dbc_path, DecodeOptions(workers=1))
    report.merge_decode(path, summary)
    tables = _sorted_tables(tables)
    timeouts = _timeouts_s(dbc_path)
    trig_t = tables[TRIGGER].timestamp_s if TRIGGER in tables else np.zeros(0)
    report.triggers += int(trig_t.size)
    if trig_t.size < 2:
        report.dropped[f"fewer than 2 {TRIGGER} trigger frames in {path.name}"] += max(
            0, int(trig_t.size)
        )
        return [], report
    segs = _segments(path, tables, trig_t, timeouts, model, align, report)
    report.segments += len(segs)
    return segs, report


def _segments(path, tables, trig_t, timeouts, model, align, report) -> list[LogSegment]:
    get = tables.get
    n = trig_t.size
    prev_t = np.concatenate([[-np.inf], trig_t[:-1]])
    next_t = np.concatenate([trig_t[1:], [np.inf]])
    latest = {m: _Latest(get(m), trig_t) for m in (*BURST, *SLOW, "SSI")}
    latest[TRIGGER] = _Latest(get(TRIGGER), trig_t)
    # Per-trigger state validity and its reason (first failing check wins).
    reason = np.full(n, "", dtype=object)
    for m in BURST:
        lt = latest[m]
        fresh = lt.have & (lt.ts[lt.safe] > prev_t) if lt.ts.size else np.zeros(n, bool)
        fresh &= lt.age(trig_t) <= timeouts.get(m, np.inf) + 1e-9
        reason[(reason == "") & ~fresh] = f"state: {m} missing or stale at the trigger"
    for m in SLOW:
        ok = latest[m].age(trig_t) <= timeouts.get(m, np.inf) + 1e-9
        reason[(reason == "") & ~ok] = f"state: {m} missing or stale at the trigger"

    v = latest[TRIGGER].value("WheelBasedVehicleSpeed") / 3.6
    a = latest["ACCS"].value("LongitudinalAcceleration")
    acc = latest["EEC2"].value("AccelPedalPos1")
    brk = latest["EBC1"].value("BrakePedalPos")
    sel = latest["ETC2"].value("TransSelectedGear")
    cur = latest["ETC2"].value("TransCurrentGear")
    sip = latest["ETC1"].value("TransShiftInProcess")
    rpm = latest["EEC1"].value("EngSpeed")
    act_pct = latest["EEC1"].value("ActualEngPercentTorque") + np.nan_to_num(
        latest["EEC1"].value("ActualEngPercentTorqueFract")
    )
    fric_pct = latest["EEC3"].value("NominalFrictionPercentTorque")
    lph = latest["LFE1"].value("EngFuelRate")
    tref = latest["EC1"].value("EngReferenceTorque")
    a_des = model.pedals.to_accel(np.nan_to_num(acc), np.nan_to_num(brk))
    num_gears = model.spec.drivetrain.num_gears
    values = {
        "speed (CCVS1)": v,
        "acceleration (ACCS)": a,
        "accelerator pedal (EEC2)": acc,
        "brake pedal (EBC1)": brk,
        "selected gear (ETC2)": sel,
        "current gear (ETC2)": cur,
        "shift in process (ETC1)": sip,
        "engine speed (EEC1)": rpm,
        "engine torque (EEC1)": act_pct,
        "friction torque (EEC3)": fric_pct,
        "fuel rate (LFE1)": lph,
        "reference torque (EC1)": tref,
    }
    for what, arr in values.items():
        reason[(reason == "") & ~np.isfinite(arr)] = f"state: {what} not available"
    bad_gear = ~((sel >= 1) & (sel <= num_gears) & (cur >= 1) & (cur <= num_gears))
    reason[(reason == "") & bad_gear] = "state: gear outside 1..N (neutral or invalid)"
    state_ok = reason == ""

    # Command window of period k: (t_k, first EcoStatus after t_k] or (t_k, t_{k+1}).
    st = get("EcoStatus")
    st_ts = st.timestamp_s if st is not None else np.zeros(0)
    j = np.searchsorted(st_ts, trig_t, side="right")
    first_status = np.where(j < st_ts.size, st_ts[np.minimum(j, max(st_ts.size - 1, 0))], np.inf)
    end = np.where(first_status < next_t, first_status, np.nextafter(next_t, -np.inf))
    # The controller's heartbeat advances by one per cycle: a jump means periods are missing
    # from the log even where the timestamps cannot tell (wall-clock stamps of a lockstep run).
    has_status = first_status < next_t
    hb = np.full(n, np.nan)
    if st_ts.size:
        hb_all = st.as_float("EcoHeartbeatCounter")
        hb = np.where(has_status, hb_all[np.minimum(j, st_ts.size - 1)], np.nan)
    win = {m: _InWindow(get(m), trig_t, end) for m in COMMANDS}

    dt = model.spec.drivetrain
    gear_i = np.clip(np.nan_to_num(cur, nan=1.0), 1, num_gears).astype(np.int64)
    ratio = dt.total_ratio(gear_i)
    tsc1_mode = win["TSC1"].value("EngOverrideCtrlMode")
    tsc1_pct = win["TSC1"].value("EngRqedTorque_TorqueLimit") + np.nan_to_num(
        win["TSC1"].value("EngRqedTorqueHighResolution")
    )
    torque_ctl = win["TSC1"].have & (tsc1_mode == 2)  # 10b torque control
    engine_net = (tsc1_pct - fric_pct) / 100.0 * tref
    wheel_engine = np.where(
        torque_ctl, engine_to_wheel_torque(engine_net, ratio, dt.driveline_efficiency), 0.0
    )
    xbr_mode = win["XBR"].value("XBRCtrlMode")
    xbr_active = win["XBR"].have & ((xbr_mode == 1) | (xbr_mode == 2))
    xbr_dem = win["XBR"].value("ExternalAccelerationDemand")
    brake_nm = np.where(
        xbr_active,
        xbr_accel_to_brake_torque(np.nan_to_num(xbr_dem), model.spec.mass_kg, dt.wheel_radius_m),
        0.0,
    )
    wheel_applied = wheel_engine + brake_nm
    scale = model.torque_scale_nm
    torque_applied = wheel_applied / scale
    tc1 = win["TC1"].value("TransRequestedGear")
    gear_cmd_tc1 = np.array(
        [_TC1_GEAR.get(round(g - _TC1_OFFSET), -1) if g == g else -1 for g in tc1], np.int64
    )

    bt, bg = win["EcoBhvTorque"], win["EcoBhvGear"]
    have_bhv = bt.have & bg.have
    same_step = bt.value("BhvStepCounter") == bg.value("BhvGearStepCounter")
    have_bhv &= same_step
    b_action = bt.value("BhvTorqueAction")
    b_logp = bt.value("BhvLogProb")
    b_std = bt.value("BhvTorqueStd")
    b_gear = bg.value("BhvGearAction")
    probs = np.stack(
        [bg.value("BhvGearProbDown"), bg.value("BhvGearProbHold"), bg.value("BhvGearProbUp")],
        axis=1,
    )
    have_bhv &= np.isfinite(b_action) & np.isfinite(b_logp) & np.isfinite(b_gear)

    mask = dt.feasible_shift_mask(np.nan_to_num(v), gear_i, np.nan_to_num(sip) >= 1.0)

    # Discontinuities between trigger k and k+1, and what they invalidate: after one, a value
    # counts only once it was received again (EC1's reference torque is configuration and
    # stays valid; EEC3 is sent every 250 ms and would otherwise carry over a dropout).
    interval_s = np.diff(trig_t)
    time_gap = interval_s > align.gap_factor * align.control_period_s
    lost_trigger = _count_between(get("ETC2"), trig_t[:-1], trig_t[1:]) > 1
    hb_jump = np.isfinite(hb[:-1]) & np.isfinite(hb[1:]) & (np.mod(hb[1:] - hb[:-1], 16) != 1)
    disc = time_gap | lost_trigger | hb_jump
    # Where in (t_k, t_k+1] the data were lost is unknown, so after a discontinuity every value
    # must be received after t_k+1 again (the state at t_k+1 itself is never trusted).
    epoch = np.full(n, -np.inf)
    for i in range(1, n):
        epoch[i] = trig_t[i] if disc[i - 1] else epoch[i - 1]
    for m in (*BURST, "EEC3"):
        lt = latest[m]
        ok = lt.have & (lt.ts[lt.safe] > epoch) if lt.ts.size else np.zeros(n, bool)
        stale = state_ok & ~ok
        reason[stale] = f"state: {m} not received again since a gap in the log"
        state_ok &= ~stale

    # Transition k uses state k and k+1.
    kept_idx = []
    for k in range(n - 1):
        why = ""
        interval = float(interval_s[k])
        if time_gap[k]:
            why = "gap: trigger interval above the gap threshold"
            report.gaps.append(
                {"file": path.name, "after_s": float(trig_t[k]), "gap_s": interval, "kind": "time"}
            )
        elif lost_trigger[k]:
            why = f"missing trigger: two sensor bursts between {TRIGGER} frames"
        elif hb_jump[k]:
            why = "controller counter jump: EcoStatus heartbeat skipped (periods missing)"
            report.gaps.append(
                {
                    "file": path.name,
                    "after_s": float(trig_t[k]),
                    "gap_s": interval,
                    "kind": "heartbeat",
                }
            )
        elif not state_ok[k]:
            why = str(reason[k])
        elif not state_ok[k + 1]:
            why = "next " + str(reason[k + 1])
        elif not torque_ctl[k]:
            why = (
                "controller passive or silent (no TSC1 torque control in the period): the "
                "engine followed the driver, whose torque is not on the bus"
            )
        if why:
            report.dropped[why] += 1
        else:
            kept_idx.append(k)
    kept = np.asarray(kept_idx, np.int64)
    if kept.size == 0:
        return []

    k, k1 = kept, kept + 1
    sel_i = np.round(sel).astype(np.int64)
    gcmd = gear_cmd_tc1[k].copy()
    from_state = gcmd < 0
    gcmd[from_state] = (np.sign(sel_i[k1] - sel_i[k]) + 1)[from_state]
    report.gear_from_state += int(from_state.sum())
    forbidden = mask[k][np.arange(k.size), gcmd] == 0
    policy_mask = _decision_period_mask(
        mask, trig_t, k, gcmd, forbidden, align.gear_decision_steps, align.control_period_s, report
    )
    gmask = policy_mask[k].astype(np.float32)
    torque_norm = torque_applied[k].copy()
    torque_match = have_bhv[k] & (
        np.abs(np.clip(b_action[k], -1, 1) - np.clip(torque_norm, -1, 1)) <= align.action_match_tol
    )
    gear_match = have_bhv[k] & (np.nan_to_num(b_gear[k], nan=-1) == gcmd)
    match = torque_match & gear_match
    # behaviour frames present but describing another action than the applied one: the
    # supervisor clamped, rate-limited or interlocked the sample (counted over the rows kept)
    changed = have_bhv[k] & ~match & ~forbidden
    report.supervisor_changed += int(changed.sum())
    report.supervisor_changed_torque += int((changed & ~torque_match).sum())
    report.supervisor_changed_gear += int((changed & ~gear_match).sum())
    p_taken = probs[k, np.clip(gcmd, 0, 2)]
    log_mu_d = np.where(match, np.log(np.maximum(p_taken, 1e-30)), 0.0)
    log_mu_c = np.where(match, b_logp[k] - log_mu_d, DIRAC_LOG_DENSITY)
    torque_norm = np.where(match, b_action[k], torque_norm)
    wheel_t = np.where(match, np.clip(b_action[k], -1, 1) * scale, wheel_applied[k])
    mu_src = np.where(match, 0, 1)

    engine_net_next = (act_pct[k1] - fric_pct[k1]) / 100.0 * tref[k1]
    r, terms = period_reward(
        model,
        a_des[k],
        a[k1],
        wheel_t,
        lph[k1] * DIESEL_DENSITY_KG_PER_L / 3.6,
        sel[k],
        sel[k1],
        v[k1],
        rpm[k1],
        engine_net_next,
        sip[k1] >= 1.0,
    )
    obs = np.stack([v, a, a_des, sel], axis=1).astype(np.float32)

    # Segments: runs of consecutive kept k; a forbidden gear command cuts (and drops) a row.
    keep = ~forbidden
    if forbidden.any():
        report.dropped["gear command outside the feasible-shift mask of the state"] += int(
            forbidden.sum()
        )
    segs: list[LogSegment] = []
    sel_rows = np.flatnonzero(keep)
    if sel_rows.size == 0:
        return []
    kk = k[sel_rows]
    breaks = np.flatnonzero(np.diff(kk) != 1) + 1
    for part in np.split(np.arange(sel_rows.size), breaks):
        rws = sel_rows[part]
        kr = k[rws]
        t = kr.size
        truncated = np.zeros(t, bool)
        truncated[-1] = True
        tr = Transitions(
            obs=obs[kr],
            gear_mask=gmask[rws],
            torque_norm=torque_norm[rws].astype(np.float32),
            gear_cmd=gcmd[rws],
            reward=r[rws].astype(np.float32),
            terminal=np.zeros(t, bool),
            truncated=truncated,
            log_mu_c=log_mu_c[rws].astype(np.float32),
            log_mu_d=log_mu_d[rws].astype(np.float32),
            next_obs=obs[kr + 1],
            next_gear_mask=policy_mask[kr + 1].astype(np.float32),
        )
        segs.append(
            LogSegment(
                source=str(path),
                time_s=trig_t[kr],
                transitions=tr,
                mu_source=mu_src[rws],
                wheel_torque_nm=wheel_t[rws],
                reward_terms=terms[rws],
                torque_std=np.where(match[rws], b_std[kr], np.nan),
            )
        )
    n_kept = sum(len(s) for s in segs)
    report.kept += n_kept
    for s in segs:
        for i, c in zip(*np.unique(s.mu_source, return_counts=True)):
            report.mu[MU_SOURCES[int(i)]] += int(c)
    return segs


def _decision_period_mask(
    mask: np.ndarray,
    trig_t: np.ndarray,
    k: np.ndarray,
    gcmd: np.ndarray,
    forbidden: np.ndarray,
    period_steps: int,
    period_s: float,
    report: QualityReport,
) -> np.ndarray:
    """The masks the learned policy sees: its gear decision period on top of feasibility.

    Decision periods are every ``period_steps``-th period number (time since the log's first
    trigger / T), at the phase where most logged shifts fall: a logger with the same period
    shifted only there, whatever start-up bursts shifted its cycle count by. A logged shift off
    that grid (a logger with another period) stays allowed at its own row, so the behaviour
    action is possible under the stored mask; those rows are counted in the report's notes.
    """
    if period_steps <= 1:
        return mask
    period = np.round((trig_t - trig_t[0]) / period_s).astype(np.int64)
    shifted = (gcmd != 1) & ~forbidden
    counts = np.bincount(period[k[shifted]] % period_steps, minlength=period_steps)
    phase = int(np.argmax(counts)) if shifted.any() else 0
    out = mask.copy()
    out[(period - phase) % period_steps != 0, 0::2] = False
    off_grid = shifted & ((period[k] - phase) % period_steps != 0)
    out[k[off_grid], gcmd[off_grid]] = True
    if off_grid.any():
        report.notes.append(
            f"{int(off_grid.sum())} logged shift(s) off the {period_steps}-period gear decision "
            f"grid (phase {phase}): kept, allowed at their own rows"
        )
    return out


def transitions_from_logs(
    paths: list[str | Path],
    dbc: str | Path | None = None,
    model: RewardModel | None = None,
    align: AlignConfig | None = None,
) -> LogTransitions:
    """:func:`transitions_from_log` over several logs (each its own segments); one report."""
    report = QualityReport()
    segments: list[LogSegment] = []
    for p in paths:
        segs, _ = transitions_from_log(p, dbc, model, align, report)
        segments.extend(segs)
    if report.kept and report.mu.get("logged", 0) == 0:
        report.notes.append(
            "no behaviour frames (EcoBhvTorque/EcoBhvGear) match the applied actions: the logs "
            "come from a deterministic or foreign controller; mu is unknown"
        )
    return LogTransitions(segments, report)
