"""How much fuel can a powertrain policy save on a cycle? The figures behind issue 5's target.

    python bench/fuel_ceiling.py                       # ftp_hudds, artemis_urban, wltc3 (~3 min)
    python bench/fuel_ceiling.py --cycle ftp_hudds --json out.json

For each cycle it prints

1. the baseline's fuel budget (``plant_sim.fuel_budget``): idle at standstill, fuel under load,
   positive engine work and its BSFC, brake energy at the wheels;
2. the *same-motion ceiling*: the MPG of a policy that delivers the baseline's positive engine
   work entirely at the map's best BSFC point (an engine that cannot exist: every gear and
   every torque at once optimal), as a gain over the baseline;
3. the DP oracle (optimal shifting on the known cycle, the baseline's torque), as a gain;
4. torque-shaping probes: the baseline with its acceleration demand scaled (positive part x k),
   low-pass filtered (time constant tau) or its braking softened — the ways a policy that sees
   only [V, A_e, A_des, n_g] could change the motion. Each row gives MPG %, accel RMSE, shifts
   and collisions, so the RMSE <= 0.40 m/s² budget can be read against the fuel.

Issue 5 asks RL A for >= +10 % on ftp_hudds at RMSE <= 0.40 and issue 6 the offline policy for
>= +5 %; compare them with rows 2-4.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from controller.baseline import BaselineController, baseline_wheel_torque_nm
from controller.policy_api import OBS_ACCEL_DES, OBS_GEAR, OBS_SPEED
from plant_sim.fuel_budget import best_bsfc, same_motion_ceiling_of_run
from plant_sim.params import PlantParams
from plant_sim.rollout import run_dp, run_policy


@dataclass
class ShapedBaseline(BaselineController):
    """The baseline's shifting with a reshaped acceleration demand (a probe, not a product).

    a = A_des; positive part scaled by ``scale``; then a first-order low-pass with time constant
    ``tau_s``; negative part scaled by ``brake_scale``; the baseline's inverse dynamics turn the
    result into wheel torque.
    """

    scale: float = 1.0
    tau_s: float = 0.0
    brake_scale: float = 1.0
    period_s: float = 0.1
    name: str = "shaped"

    def reset(self, num_vehicles: int) -> None:
        self._filtered = np.zeros(num_vehicles)

    def act(self, obs, gear_mask, signals):
        obs = np.asarray(obs, dtype=np.float64)
        a = obs[:, OBS_ACCEL_DES]
        a = np.where(a > 0, a * self.scale, a)
        alpha = self.period_s / (self.tau_s + self.period_s)
        self._filtered = self._filtered + alpha * (a - self._filtered)
        a = np.where(self._filtered < 0, self._filtered * self.brake_scale, self._filtered)
        _, cmd = super().act(obs, gear_mask, signals)
        gear = np.rint(obs[:, OBS_GEAR]).astype(np.int64)
        torque = baseline_wheel_torque_nm(
            a, obs[:, OBS_SPEED], gear, signals.clutch_engaged, signals.grade_rad, self.spec
        )
        return torque, cmd


PROBES = (
    ("accel x0.8", {"scale": 0.8}),
    ("accel x0.6", {"scale": 0.6}),
    ("low-pass 0.5 s", {"tau_s": 0.5}),
    ("low-pass 1 s", {"tau_s": 1.0}),
    ("low-pass 2 s", {"tau_s": 2.0}),
    ("braking x0.7", {"brake_scale": 0.7}),
    ("braking x0.5", {"brake_scale": 0.5}),
)


def _row(label: str, m, base_mpg: float) -> dict:
    return {
        "controller": label,
        "mpg": m.mpg,
        "gain_pct": 100.0 * (m.mpg / base_mpg - 1.0),
        "accel_rmse": m.accel_rmse,
        "shifts": m.shifts,
        "collisions": m.collisions,
    }


def analyse(cycle: str, params: PlantParams) -> dict:
    """Budget, ceiling, DP and probes of one cycle."""
    spec = params.vehicle
    base = run_policy(BaselineController(spec=spec), cycle, params)
    from controller.engine_map import load_engine_map

    emap = load_engine_map()
    bsfc_min, at_rpm, at_nm = best_bsfc(emap)
    mpg_base = base.metrics.mpg
    ceiling = same_motion_ceiling_of_run(
        base.trace, mpg_base, params.control_period_s, spec.wheel_radius_m, emap, bsfc_min
    )
    rows = [_row("baseline", base.metrics, mpg_base)]
    rows.append(_row("DP shifting (oracle)", run_dp(cycle, params).metrics, mpg_base))
    for label, kw in PROBES:
        m = run_policy(ShapedBaseline(spec=spec, **kw), cycle, params, record_trace=False).metrics
        rows.append(_row(label, m, mpg_base))
    return {
        "cycle": cycle,
        "budget": ceiling.budget.to_json(),
        "best_bsfc": {"g_per_kwh": bsfc_min, "speed_rpm": at_rpm, "torque_nm": at_nm},
        "ceiling_gain_pct": ceiling.gain_pct,
        "ceiling_mpg": ceiling.mpg,
        "rows": rows,
    }


def _print(res: dict) -> None:
    b = res["budget"]
    tot = b["total_fuel_g"]
    print(f"\n== {res['cycle']} ==")
    shares = ", ".join(
        f"{name} {100 * b[key] / tot:.1f} %"
        for name, key in (
            ("standstill idle", "standstill_fuel_g"),
            ("under load", "load_fuel_g"),
            ("other moving", "other_moving_fuel_g"),
        )
    )
    print(f"baseline fuel {tot / 1000:.3f} kg: {shares}")
    bb = res["best_bsfc"]
    print(
        f"positive engine work {b['positive_work_kwh']:.2f} kWh at {b['load_bsfc_g_per_kwh']:.1f} "
        f"g/kWh (map best {bb['g_per_kwh']:.1f} g/kWh at {bb['speed_rpm']:.0f} rpm / "
        f"{bb['torque_nm']:.0f} N·m); brake energy at the wheels {b['brake_energy_kwh']:.2f} kWh"
    )
    print(
        f"same-motion ceiling (all work at the best BSFC): {res['ceiling_mpg']:.3f} MPG, "
        f"{res['ceiling_gain_pct']:+.2f} %"
    )
    print(f"{'controller':<22} {'MPG':>7} {'gain %':>8} {'RMSE':>6} {'shifts':>6} {'coll':>4}")
    for r in res["rows"]:
        print(
            f"{r['controller']:<22} {r['mpg']:7.3f} {r['gain_pct']:+8.2f} {r['accel_rmse']:6.3f} "
            f"{r['shifts']:6d} {r['collisions']:4d}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycle", action="append", help="cycle name (repeatable)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    cycles = args.cycle or ["ftp_hudds", "artemis_urban", "wltc3"]
    params = PlantParams()
    out = []
    for c in cycles:
        res = analyse(c, params)
        _print(res)
        out.append(res)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
