"""The supervisor's configuration: every number it enforces, with its documented default.

:class:`Limits` is frozen and validated on construction (a bad value is a ``ValueError`` naming
the field), so a running supervisor never sees an inconsistent configuration. The table in
docs/safety.md ("Limits and why") says where each default comes from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from controller.supervisor.enums import TORQUE_RANGE_PCT, TORQUE_RESOLUTION_PCT, XBR_MIN_MPS2, Pgn


@dataclass(frozen=True)
class Limits:
    """Every number the supervisor enforces, with the documented default (docs/safety.md).

    Rates are per second and are integrated over the time between calls (capped at
    ``control_period_s``), so calling :func:`step` at 10 ms or at 100 ms gives the same limits.
    """

    # timing ---------------------------------------------------------------------------------
    control_period_s: float = 0.1
    """Policy period. Also the cap on the time step used to integrate rate limits."""
    eec1_period_s: float = 0.020
    """Nominal EEC1 period (DBC ``GenMsgCycleTime`` 20 ms)."""
    eec2_period_s: float = 0.050
    """Nominal EEC2 period (50 ms)."""
    etc1_period_s: float = 0.010
    """Nominal ETC1 period (10 ms)."""
    etc2_period_s: float = 0.100
    """Nominal ETC2 period (100 ms)."""
    ccvs1_period_s: float = 0.100
    """Nominal CCVS1 period (100 ms)."""
    ebc1_period_s: float = 0.100
    """Nominal EBC1 period (100 ms)."""
    lfe1_period_s: float = 0.100
    """Nominal LFE1 period (100 ms). Not critical: for the loop's own freshness checks."""
    accs_period_s: float = 0.020
    """Nominal ACCS period (20 ms). Not critical here: for the loop's own freshness checks."""
    eec3_period_s: float = 0.250
    """Nominal EEC3 period (250 ms). Not critical here: for the loop's own freshness checks."""
    stale_factor: float = 3.0
    """A reading older than ``stale_factor`` x its PGN period is stale (Part B row 1)."""
    invalid_hold_periods: float = 1.5
    """An invalid sample is replaced by the last good one only if that good sample is at most
    this many periods older, and the invalid sample itself at most this old: one bad sample in a
    row is bridged, two are not (Part B row 2). 1.5 leaves half a period for jitter."""
    fallback_hold_s: float = 0.05
    """Time FALLBACK is reported before PASSIVE (5 TSC1 frames of 00b at 10 ms)."""
    entry_hold_s: float = 1.0
    """Entry conditions must hold this long before an enable edge is accepted, counted again
    from every hand-back (re-entry only after a healthy period)."""
    soft_handback_max_s: float = 1.0
    """A soft hand-back that has not converged on the driver's demand by then ends anyway."""

    # torque envelope (TSC1, % of the engine reference torque) -----------------------------
    torque_min_pct: float = 0.0
    """Lowest torque request. Engines accept 0..125 %; negative values are for retarders."""
    torque_max_pct: float = 100.0
    """Highest torque request: 100 % is the reference (peak) torque; more is meaningless."""
    authority_up_pct: float = 20.0
    """The request may exceed the driver's demand (EEC1 SPN 512) by at most this."""
    authority_down_pct: float = 40.0
    """The request may undercut the driver's demand by at most this (Part B row 6)."""
    rate_away_pct_per_s: float = 50.0
    """Growth of |request - driver demand|: 0.5 %-pt per 10 ms (Part B row 6, "ramp up slow")."""
    rate_toward_pct_per_s: float = 200.0
    """Return towards the driver's demand: 2 %-pt per 10 ms (Part B R-soft, "ramp down fast")."""
    rt_window_s: float = 0.25
    """Real-time window (panda ``MAX_RT_INTERVAL``): a tumbling window on the offset."""
    rt_max_delta_pct: float = 15.0
    """Offset growth allowed per real-time window; 20 % above the nominal 12.5 %-pt."""

    # brake (XBR) --------------------------------------------------------------------------------
    brake_min_accel_mps2: float = -1.5
    """Strongest external deceleration demand the policy may ask for."""
    brake_apply_jerk_mps3: float = 2.5
    """Brake demand may get stronger at most this fast (ISO 15622 ACC jerk figure)."""
    brake_release_jerk_mps3: float = 5.0
    """Brake demand may get weaker at most this fast while the policy is in control."""
    xbr_max_accel_pedal_pct: float = 0.0
    """No brake demand while the accelerator pedal (EEC2 SPN 91) is above this."""

    # driver overrides and operating window -----------------------------------------------------
    brake_hands_back: bool = True
    """Service brake applied (CCVS1 SPN 597, EBC1 SPN 521) = driver override -> R-hard, as in
    Part B. False: stay ACTIVE while braking but with no added torque and no XBR."""
    brake_pedal_pressed_pct: float = 0.0
    """Brake pedal position above this counts as braking."""
    active_speed_min_kph: float = 20.0
    """ACTIVE only at or above this wheel-based speed (Part B's example window)."""
    active_speed_max_kph: float = 100.0
    """ACTIVE only at or below this wheel-based speed."""
    speed_mismatch_max_mps: float = 2.0
    """Wheel speed vs output-shaft speed disagreement that hands back (panda MAX_SPEED_DELTA)."""

    # plausibility ------------------------------------------------------------------------------
    vehicle_speed_plausible_max_kph: float = 150.0
    """Above this the wheel-based speed is implausible (top gear at max rpm is ~146 km/h)."""
    vehicle_speed_max_rate_kph_per_s: float = 30.0
    """Larger jumps between good samples are implausible (Part B: 3 km/h per 100 ms)."""
    engine_speed_plausible_max_rpm: float = 3000.0
    """Above this the engine speed is implausible (Part B row 2)."""
    gear_plausible_min: int = -2
    """Lowest plausible current gear (two reverse gears)."""

    # drivetrain and shift interlocks ----------------------------------------------------------
    gear_ratios: tuple[float, ...] = (11.706, 8.20, 6.06, 4.49, 3.32, 2.46, 1.82, 1.35, 1.00, 0.74)
    """Forward gear ratios, first gear first (Eaton Fuller RTLO-12610B)."""
    final_drive_ratio: float = 4.33
    """Axle ratio, for the wheel vs output-shaft speed cross-check."""
    wheel_radius_m: float = 0.498
    """Dynamic wheel radius (paper Table 1), for the same cross-check."""
    idle_speed_rpm: float = 600.0
    """Engine idle speed."""
    max_engine_speed_rpm: float = 2500.0
    """Governed maximum engine speed."""
    shift_rpm_margin_rpm: float = 200.0
    """Predicted post-shift speed must lie in [idle + margin, max - margin] (Part B row 6)."""
    shift_dwell_s: float = 3.0
    """Minimum time between shift requests, and after any observed gear change."""
    shift_ack_timeout_s: float = 0.5
    """A shift request is repeated until the TCM reports a shift or a new gear, at most this."""

    # integrity -------------------------------------------------------------------------------
    counter_strikes_max: int = 5
    """panda-style strike counter (+1 bad counter/checksum, -1 good frame): invalid at this."""
    wrong_dlc_consecutive_max: int = 3
    """This many consecutive wrong-length frames of a critical PGN count as stale."""
    send_failures_max: int = 2
    """Consecutive steps with a failed send that hand back and ask the loop to exit."""
    policy_max_age_s: float = 0.2
    """A proposal older than this (two policy periods) is stale (Part B row 10)."""
    policy_bad_consecutive_max: int = 3
    """This many consecutive invalid proposals latch FAULT."""
    policy_bad_window_max: int = 5
    """This many invalid proposals within ``policy_bad_window_s`` latch FAULT."""
    policy_bad_window_s: float = 1.0
    """Window for ``policy_bad_window_max``."""

    def __post_init__(self) -> None:
        self._check_numbers()
        self._check_torque_brake_speed()
        self._check_drivetrain()
        self._check_counts()
        # Cached lookup tables (not fields: derived, never overridden, ignored by eq/repr).
        periods = {pgn: getattr(self, f"{pgn.name.lower()}_period_s") for pgn in Pgn}
        object.__setattr__(self, "_period_by_pgn", periods)
        object.__setattr__(
            self, "_stale_by_pgn", {pgn: self.stale_factor * x for pgn, x in periods.items()}
        )
        pct, torque = (0.0, 100.0), (TORQUE_RANGE_PCT[0], TORQUE_RANGE_PCT[1])
        rpm_max = self.engine_speed_plausible_max_rpm
        plausible = {
            "driver_demand_pct": torque,
            "actual_torque_pct": torque,
            "accel_pedal_pct": pct,
            "brake_pedal_pct": pct,
            "max_available_pct": pct,
            "engine_speed_rpm": (0.0, rpm_max),
            "vehicle_speed_kph": (0.0, self.vehicle_speed_plausible_max_kph),
            "output_shaft_speed_rpm": (0.0, rpm_max / self.gear_ratios[-1]),
        }
        # [lo, hi] of every float signal (controller.supervisor.signals.plausible)
        object.__setattr__(self, "_plausible_range", plausible)

    def _check_numbers(self) -> None:
        """Every field a finite number; periods, rates and ratios > 0; holds and margins >= 0."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "gear_ratios":
                continue
            if isinstance(v, bool):
                continue
            _require(isinstance(v, (int, float)) and math.isfinite(v), f.name, v, "a finite number")
        for name in (
            "control_period_s",
            "eec1_period_s",
            "eec2_period_s",
            "etc1_period_s",
            "etc2_period_s",
            "ccvs1_period_s",
            "ebc1_period_s",
            "lfe1_period_s",
            "accs_period_s",
            "eec3_period_s",
            "rt_window_s",
            "rt_max_delta_pct",
            "rate_away_pct_per_s",
            "rate_toward_pct_per_s",
            "brake_apply_jerk_mps3",
            "brake_release_jerk_mps3",
            "final_drive_ratio",
            "wheel_radius_m",
            "idle_speed_rpm",
            "policy_max_age_s",
            "policy_bad_window_s",
            "speed_mismatch_max_mps",
            "vehicle_speed_max_rate_kph_per_s",
        ):
            _require(getattr(self, name) > 0, name, getattr(self, name), "> 0")
        for name in (
            "fallback_hold_s",
            "entry_hold_s",
            "soft_handback_max_s",
            "shift_dwell_s",
            "shift_ack_timeout_s",
            "shift_rpm_margin_rpm",
            "authority_up_pct",
            "authority_down_pct",
            "brake_pedal_pressed_pct",
            "xbr_max_accel_pedal_pct",
            "active_speed_min_kph",
        ):
            _require(getattr(self, name) >= 0, name, getattr(self, name), ">= 0")
        _require(self.stale_factor >= 1, "stale_factor", self.stale_factor, ">= 1")
        _require(
            1 <= self.invalid_hold_periods < self.stale_factor,
            "invalid_hold_periods",
            self.invalid_hold_periods,
            f"in [1, stale_factor={self.stale_factor})",
        )

    def _check_torque_brake_speed(self) -> None:
        """Torque limits on the TSC1 range and grid, brake limit on XBR's, speed window."""
        lo, hi = TORQUE_RANGE_PCT
        for name in ("torque_min_pct", "torque_max_pct", "authority_up_pct", "authority_down_pct"):
            v = getattr(self, name)
            _require(lo <= v <= hi, name, v, f"within [{lo}, {hi}] %")
            _require(
                abs(v / TORQUE_RESOLUTION_PCT - round(v / TORQUE_RESOLUTION_PCT)) < 1e-9,
                name,
                v,
                f"a multiple of the TSC1 resolution {TORQUE_RESOLUTION_PCT} %",
            )
        _require(
            self.torque_min_pct < self.torque_max_pct,
            "torque_min_pct",
            self.torque_min_pct,
            f"< torque_max_pct={self.torque_max_pct}",
        )
        _require(
            XBR_MIN_MPS2 <= self.brake_min_accel_mps2 < 0,
            "brake_min_accel_mps2",
            self.brake_min_accel_mps2,
            f"in [{XBR_MIN_MPS2}, 0)",
        )
        _require(
            self.active_speed_min_kph < self.active_speed_max_kph,
            "active_speed_min_kph",
            self.active_speed_min_kph,
            f"< active_speed_max_kph={self.active_speed_max_kph}",
        )
        _require(
            self.active_speed_max_kph <= self.vehicle_speed_plausible_max_kph,
            "active_speed_max_kph",
            self.active_speed_max_kph,
            f"<= vehicle_speed_plausible_max_kph={self.vehicle_speed_plausible_max_kph}",
        )

    def _check_drivetrain(self) -> None:
        """Gear ratios descending and positive; the shift speed window not empty."""
        r = self.gear_ratios
        _require(
            isinstance(r, tuple) and len(r) >= 1,
            "gear_ratios",
            r,
            "a non-empty tuple (first gear first)",
        )
        for i, x in enumerate(r):
            _require(
                isinstance(x, (int, float)) and math.isfinite(x) and x > 0,
                f"gear_ratios[{i}]",
                x,
                "a finite ratio > 0",
            )
        for i in range(1, len(r)):
            _require(
                r[i] < r[i - 1], f"gear_ratios[{i}]", r[i], f"< gear_ratios[{i - 1}]={r[i - 1]}"
            )
        _require(
            self.idle_speed_rpm + self.shift_rpm_margin_rpm
            < self.max_engine_speed_rpm - self.shift_rpm_margin_rpm,
            "shift_rpm_margin_rpm",
            self.shift_rpm_margin_rpm,
            f"small enough that idle + margin < max - margin (idle {self.idle_speed_rpm}, "
            f"max {self.max_engine_speed_rpm})",
        )
        _require(
            self.max_engine_speed_rpm <= self.engine_speed_plausible_max_rpm,
            "max_engine_speed_rpm",
            self.max_engine_speed_rpm,
            f"<= engine_speed_plausible_max_rpm={self.engine_speed_plausible_max_rpm}",
        )

    def _check_counts(self) -> None:
        """Counter thresholds are integers >= 1; the lowest plausible gear is <= 0."""
        for name in (
            "counter_strikes_max",
            "wrong_dlc_consecutive_max",
            "send_failures_max",
            "policy_bad_consecutive_max",
            "policy_bad_window_max",
        ):
            v = getattr(self, name)
            _require(isinstance(v, int) and v >= 1, name, v, "an integer >= 1")
        _require(
            isinstance(self.gear_plausible_min, int) and self.gear_plausible_min <= 0,
            "gear_plausible_min",
            self.gear_plausible_min,
            "an integer <= 0",
        )

    @property
    def n_gears(self) -> int:
        """Number of forward gears."""
        return len(self.gear_ratios)

    def period_s(self, pgn: Pgn) -> float:
        """Nominal period of ``pgn``."""
        return self._period_by_pgn[pgn]

    def stale_after_s(self, pgn: Pgn) -> float:
        """Age above which a reading of ``pgn`` is stale (``stale_factor`` x period)."""
        return self._stale_by_pgn[pgn]


def _require(ok: bool, name: str, value: object, what: str) -> None:
    if not ok:
        raise ValueError(f"Limits.{name} = {value!r}: must be {what}")
