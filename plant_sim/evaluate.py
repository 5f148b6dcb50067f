"""``ecoshift evaluate``: run a controller over drive cycles in process and report the metrics.

    ecoshift evaluate --controller baseline --cycle ftp_hudds --cycle artemis_urban --json out.json

``--controller`` is ``baseline`` (the paper's baseline), ``dp`` (baseline torque with the
DP-optimal gear schedule planned on the baseline's demand trace) or a policy file whose suffix
has a loader in :data:`plant_sim.rollout.POLICY_FILE_LOADERS` (the controller issue adds
``.onnx``). ``--cycle`` takes a shipped name, ``all`` (every shipped cycle) or a path to a
``time_s,speed_mps`` CSV, and may be repeated.

The JSON file has the shape (later tools rely on these keys)::

    {"controller": "baseline", "control_period_s": 0.1,
     "cycles": {"ftp_hudds": {"mpg": ..., "fuel_kg": ..., "l_per_100km": ..., "accel_rmse": ...,
                              "shifts": ..., "shift_overrides": ..., "collisions": ...,
                              "min_gap_m": ..., "distance_km": ..., "duration_s": ...,
                              "steps": ..., "wall_time_s": ..., "operating_points": {...}}}}

A controller other than ``baseline`` is also run as the baseline on the same cycles, for the
table's ``vs base`` column and each cycle's ``mpg_pct_vs_baseline`` (MPG gain in %).
Non-finite numbers (MPG of a run that burnt no fuel) are written as null.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from plant_sim.cycles import Cycle, CycleError, load_cycle, shipped_cycle_names
from plant_sim.metrics import JSON_KEYS, operating_points
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile, GradeProfileError, load_grade_profile
from plant_sim.rollout import PolicyError, RunResult, make_policy, run_dp, run_policy


def build_parser() -> argparse.ArgumentParser:
    """The ``evaluate`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="ecoshift evaluate",
        description="Run a controller over drive cycles in the in-process plant and report "
        "MPG, fuel, acceleration RMSE, shifts and collisions.",
    )
    parser.add_argument(
        "--controller",
        default="baseline",
        help="baseline, dp (DP-optimal shifting oracle) or a policy file (default: baseline)",
    )
    parser.add_argument(
        "--cycle",
        action="append",
        metavar="NAME_OR_CSV",
        help="shipped cycle name, 'all', or a time_s,speed_mps CSV; repeatable "
        f"(default: ftp_hudds). Shipped: {', '.join(shipped_cycle_names())}",
    )
    parser.add_argument("--json", type=Path, metavar="OUT.json", help="write the metrics here")
    parser.add_argument(
        "--runtime",
        choices=("onnxruntime", "c", "c-int8"),
        default="onnxruntime",
        help="what runs a policy file's actor: onnxruntime or the generated C (docs/deploy.md)",
    )
    parser.add_argument(
        "--grade", type=Path, metavar="CSV", help="road grade profile (position_m,grade_pct)"
    )
    parser.add_argument(
        "--control-period",
        type=float,
        default=PlantParams().control_period_s,
        metavar="S",
        help="control period in seconds (default: %(default)s)",
    )
    parser.add_argument(
        "--dp-shift-cost",
        type=float,
        default=0.5,
        metavar="G",
        help="fuel-equivalent cost of one shift in the DP oracle, grams (default: %(default)s)",
    )
    parser.add_argument(
        "--traces",
        type=Path,
        metavar="DIR",
        help="also write each run's per-step trace as DIR/<controller>_<cycle>.npz",
    )
    return parser


def _cycle_list(values: list[str] | None) -> list[str]:
    names: list[str] = []
    for value in values or ["ftp_hudds"]:
        if value == "all":
            names.extend(shipped_cycle_names())
        else:
            names.append(value)
    return names


def evaluate(
    controller: str,
    cycles: list[str],
    params: PlantParams,
    *,
    grade: GradeProfile | None = None,
    dp_shift_cost_g: float = 0.5,
    runtime: str = "onnxruntime",
) -> list[RunResult]:
    """Run ``controller`` over each cycle; cycles and a policy file are loaded (and validated)
    first, so a bad one fails before any run."""
    loaded = [load_cycle(c) for c in cycles]
    results = []
    if controller == "dp":
        for cyc in loaded:
            results.append(run_dp(cyc, params, grade=grade, shift_cost_g=dp_shift_cost_g))
        return results
    if controller != "baseline":
        policy_file = check_policy(controller)
        if policy_file is not None:
            for cyc in loaded:
                results.append(run_policy_file(str(policy_file), cyc, runtime=runtime))
            return results
    policy = make_policy(controller, params)
    for cyc in loaded:
        results.append(run_policy(policy, cyc, params, grade=grade))
    return results


def check_policy(controller: str) -> Path | None:
    """The policy file ``controller`` names (shipped names found wherever the command runs,
    :func:`controller.policy.resolve_policy_path`), verified once; None if it names no ONNX
    file. An unusable file raises :class:`PolicyError` before anything runs."""
    from controller.policy import PolicyError as FileRefused
    from controller.policy import check_policy_file, resolve_policy_path

    path = resolve_policy_path(controller)
    if path.suffix.lower() != ".onnx":
        return None
    try:
        return check_policy_file(path)
    except FileRefused as exc:
        raise PolicyError(str(exc)) from exc


def run_policy_file(path: str, cycle: Cycle, runtime: str = "onnxruntime") -> RunResult:
    """A policy file through the controller's own chain (policy → actuation → supervisor), as
    the CAN controller runs it (``plant_sim.pipeline_eval``); refused files raise PolicyError."""
    from controller.pipeline import ControlPipeline
    from controller.policy import PolicyError as FileRefused
    from plant_sim.pipeline_eval import run_pipeline

    start = time.perf_counter()
    try:
        pipeline = ControlPipeline.for_policy_file(path, runtime=runtime)
    except FileRefused as exc:
        raise PolicyError(str(exc)) from exc
    run = run_pipeline(pipeline, cycle)
    extras = {f"mode_{k.lower()}_steps": v for k, v in run.modes.items()}
    tr = run.trace
    ops = operating_points(
        tr["engine_speed_rpm"], tr["engine_torque_nm"], tr["fuel_rate_gps"], pipeline.engine_map
    )
    return RunResult(
        cycle.name, Path(path).stem, run.metrics, tr, ops, extras, time.perf_counter() - start
    )


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def results_to_json(controller: str, params: PlantParams, results: list[RunResult]) -> dict:
    """The JSON document described in the module docstring."""
    cycles: dict[str, dict] = {}
    for res in results:
        key = res.cycle
        n = 2
        while key in cycles:  # two CSVs with the same stem
            key = f"{res.cycle}#{n}"
            n += 1
        entry = res.metrics.to_json_dict()
        entry["wall_time_s"] = res.wall_time_s
        entry["operating_points"] = {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in res.operating_points.items()
        }
        entry.update(res.extras)
        cycles[key] = entry
    return {
        "controller": controller,
        "control_period_s": params.control_period_s,
        "cycles": cycles,
    }


def mpg_gain_pct(mpg: float, baseline_mpg: float) -> float:
    """MPG gain over the baseline in % (NaN when either is not a positive finite number)."""
    if not (math.isfinite(mpg) and math.isfinite(baseline_mpg) and baseline_mpg > 0):
        return math.nan
    return 100.0 * (mpg / baseline_mpg - 1.0)


def format_table(
    controller: str, results: list[RunResult], baseline: list[RunResult] | None = None
) -> str:
    """A fixed-width table of the main metrics; with ``baseline`` (the baseline's runs on the
    same cycles) a ``vs base`` column gives the MPG gain in %."""
    vs = f" {'vs base':>8}" if baseline is not None else ""
    header = (
        f"{'cycle':<16} {'MPG':>6}{vs} {'fuel kg':>8} {'L/100km':>8} {'RMSE':>6} {'shifts':>6} "
        f"{'overr.':>6} {'coll.':>5} {'min gap':>7} {'km':>7} {'s':>6} {'wall s':>6}"
    )
    lines = [f"controller: {controller}", header, "-" * len(header)]
    for i, r in enumerate(results):
        m = r.metrics
        gain = ""
        if baseline is not None:
            gain = f" {mpg_gain_pct(m.mpg, baseline[i].metrics.mpg):+7.2f}%"
        lines.append(
            f"{r.cycle:<16} {m.mpg:6.2f}{gain} {m.fuel_kg:8.3f} {m.l_per_100km:8.2f} "
            f"{m.accel_rmse:6.3f} {m.shifts:6d} {m.shift_overrides:6d} {m.collisions:5d} "
            f"{m.min_gap_m:7.2f} {m.distance_km:7.3f} {m.duration_s:6.0f} {r.wall_time_s:6.1f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift evaluate``; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        params = PlantParams(control_period_s=args.control_period)
        grade = load_grade_profile(args.grade) if args.grade else None
        cycles = _cycle_list(args.cycle)
        results = evaluate(
            args.controller,
            cycles,
            params,
            grade=grade,
            dp_shift_cost_g=args.dp_shift_cost,
            runtime=args.runtime,
        )
        baseline = None
        if args.controller != "baseline":  # the % column: the baseline on the same cycles
            baseline = evaluate("baseline", cycles, params, grade=grade)
    except (CycleError, GradeProfileError, PolicyError, ValueError) as exc:
        print(f"ecoshift evaluate: {exc}", file=sys.stderr)
        return 2
    print(format_table(args.controller, results, baseline))
    if args.traces:
        args.traces.mkdir(parents=True, exist_ok=True)
        stem = Path(args.controller).stem
        for r in results:
            if r.trace is not None:
                np.savez_compressed(args.traces / f"{stem}_{r.cycle}.npz", **r.trace)
    if args.json:
        doc = results_to_json(args.controller, params, results)
        if baseline is not None:
            for entry, b in zip(doc["cycles"].values(), baseline):
                entry["mpg_pct_vs_baseline"] = _finite_or_none(
                    mpg_gain_pct(entry["mpg"] or math.nan, b.metrics.mpg)
                )
        missing = [k for k in JSON_KEYS for e in doc["cycles"].values() if k not in e]
        assert not missing, missing
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
