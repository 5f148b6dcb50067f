"""What the plant node reports: its counters, the run result, the JSON and the text summary.

Pure data and formatting; the loop (:mod:`plant_sim.node_loop`) fills them in.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from controller.codec import Codec
from plant_sim.metrics import JSON_KEYS, RunMetrics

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
    eco_presses: int = 0
    """The driver's re-presses of the eco switch (``NodeConfig.eco_repress_after_s``)."""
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
            "eco_presses": self.eco_presses,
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
    # Imported here: the evaluate CLI pulls in the rollout code, which the node needs only for
    # this table after the run (start-up stays short). No circle: evaluate never imports us.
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
    auth = b.get("auth")
    if auth is not None:
        lines.append(
            f"authenticated commands: {auth['verified_groups']} groups verified, applied "
            f"{auth['applied']}, refused {auth['refused'] or 'none'}, never authenticated "
            f"{auth['unauthenticated'] or 'none'}"
        )
    if result.error is not None:
        lines.append(f"run INCOMPLETE after {b['periods']} periods: {result.error}")
    elif not result.completed:
        lines.append(f"stopped after {b['periods']} periods (--max-periods)")
    return "\n".join(lines)
