"""``ecoshift evaluate``: run a controller over drive cycles in process and report the metrics.

    ecoshift evaluate --controller baseline --cycle ftp_hudds --cycle artemis_urban --json out.json

``--controller`` is ``baseline`` (the paper's baseline), ``dp`` (baseline torque with the
DP-optimal gear schedule planned on the baseline's demand trace) or a policy file whose suffix
has a loader in :data:`plant_sim.rollout.POLICY_FILE_LOADERS` (the controller issue adds
``.onnx``). ``--cycle`` takes a shipped name, ``all`` (every shipped cycle) or a path to a
``time_s,speed_mps`` CSV, and may be repeated.

The run is a grid: every ``--controller`` (repeatable) × ``--grade`` variant × ``--mass``
variant × ``--cycle``. ``--grade FILE`` drives on a ``position_m,grade_pct`` profile (``flat``
is the flat road); ``--mass KG`` gives the *plant* another mass (a loaded truck) while every
controller keeps the nominal spec it was built for, as on a real truck (the DP oracle plans
with the true mass). Both are repeatable; omitted, the road is flat and the mass nominal.
``--ray`` runs the same grid as Ray tasks (``ecoshift.scale.evaluate``): the results, tables,
JSON and traces are the same as the serial run's, value for value, except the measured
``wall_time_s`` (docs/scale.md).

The JSON file has the shape (later tools rely on these keys)::

    {"controller": "baseline", "control_period_s": 0.1,
     "cycles": {"ftp_hudds": {"mpg": ..., "fuel_kg": ..., "l_per_100km": ..., "accel_rmse": ...,
                              "shifts": ..., "shift_overrides": ..., "collisions": ...,
                              "min_gap_m": ..., "distance_km": ..., "duration_s": ...,
                              "steps": ..., "wall_time_s": ..., "operating_points": {...}}}}

With more than one (controller, grade, mass) combination the file holds one such document
per combination under ``"runs"`` (each with its ``"grade"`` and ``"mass_kg"``)::

    {"control_period_s": 0.1, "runs": [{"controller": ..., "grade": null, "mass_kg": null,
                                         "cycles": {...}}, ...]}

A controller other than ``baseline`` is also compared with the baseline on the same cycles,
road and mass, for the table's ``vs base`` column and each cycle's ``mpg_pct_vs_baseline`` (MPG
gain in %).
Non-finite numbers (MPG of a run that burnt no fuel) are written as null.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant_sim.cycles import Cycle, CycleError, load_cycle, shipped_cycle_names
from plant_sim.metrics import JSON_KEYS, operating_points
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile, GradeProfileError, load_grade_profile
from plant_sim.rollout import (
    POLICY_FILE_LOADERS,
    PolicyError,
    RunResult,
    make_policy,
    run_dp,
    run_policy,
)


def build_parser() -> argparse.ArgumentParser:
    """The ``evaluate`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="ecoshift evaluate",
        description="Run a controller over drive cycles in the in-process plant and report "
        "MPG, fuel, acceleration RMSE, shifts and collisions.",
    )
    parser.add_argument(
        "--controller",
        action="append",
        help="baseline, dp (DP-optimal shifting oracle) or a policy file; repeatable "
        "(default: baseline)",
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
        "--grade",
        action="append",
        metavar="CSV",
        help="road grade profile (position_m,grade_pct) or 'flat'; repeatable: one variant "
        "each (default: flat)",
    )
    parser.add_argument(
        "--mass",
        action="append",
        type=float,
        metavar="KG",
        help="plant mass in kg (controllers keep the nominal "
        f"{PlantParams().vehicle.mass_kg:g} kg); repeatable: one variant each (default: nominal)",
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
        help="also write each run's per-step trace as DIR/<controller>_<cycle>.npz "
        "(variants add _g<grade> / _m<kg>)",
    )
    g = parser.add_argument_group("Ray (pip install -e '.[scale]'; docs/scale.md)")
    g.add_argument("--ray", action="store_true", help="run the grid as Ray tasks")
    g.add_argument(
        "--address",
        default=None,
        help="Ray cluster to join; default: $RAY_ADDRESS, else an embedded Ray on 127.0.0.1",
    )
    g.add_argument(
        "--num-cpus", type=int, default=None, metavar="N", help="CPUs of the embedded Ray"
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
                results.append(
                    run_policy_file(str(policy_file), cyc, params, grade=grade, runtime=runtime)
                )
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


def run_policy_file(
    path: str,
    cycle: Cycle,
    params: PlantParams | None = None,
    *,
    grade: GradeProfile | None = None,
    runtime: str = "onnxruntime",
) -> RunResult:
    """A policy file through the controller's own chain (policy → actuation → supervisor), as
    the CAN controller runs it (``plant_sim.pipeline_eval``); refused files raise PolicyError.

    ``params`` / ``grade`` are the plant's (the controller keeps its file's nominal spec)."""
    from controller.pipeline import ControlPipeline
    from controller.policy import PolicyError as FileRefused
    from plant_sim.pipeline_eval import run_pipeline

    start = time.perf_counter()
    try:
        pipeline = ControlPipeline.for_policy_file(path, runtime=runtime)
    except FileRefused as exc:
        raise PolicyError(str(exc)) from exc
    run = run_pipeline(pipeline, cycle, params=params, grade=grade)
    extras = {f"mode_{k.lower()}_steps": v for k, v in run.modes.items()}
    tr = run.trace
    ops = operating_points(
        tr["engine_speed_rpm"], tr["engine_torque_nm"], tr["fuel_rate_gps"], pipeline.engine_map
    )
    return RunResult(
        cycle.name, Path(path).stem, run.metrics, tr, ops, extras, time.perf_counter() - start
    )


@dataclass(frozen=True)
class EvalJob:
    """One cell of the evaluation grid: a controller on a cycle, road and plant mass."""

    controller: str
    cycle: str
    """Shipped cycle name or CSV path, as given."""
    grade: str | None = None
    """Grade profile CSV path; None: flat."""
    mass_kg: float | None = None
    """Plant mass; None: nominal."""

    @property
    def variant(self) -> tuple[str, str | None, float | None]:
        """(controller, grade, mass): the runs that share a table and a JSON document."""
        return (self.controller, self.grade, self.mass_kg)


@dataclass(frozen=True)
class EvalSettings:
    """What every job of one ``evaluate`` run shares."""

    control_period_s: float = PlantParams().control_period_s
    dp_shift_cost_g: float = 0.5
    keep_trace: bool = True
    """Keep the per-step trace in the result (``--traces``); metrics never need it."""
    runtime: str = "onnxruntime"
    """What runs a policy file's actor (``--runtime``: onnxruntime, c, c-int8)."""

    def nominal_params(self) -> PlantParams:
        return PlantParams(control_period_s=self.control_period_s)


def plan_grid(
    controllers: Sequence[str],
    cycles: Sequence[str],
    grades: Sequence[str | None] = (None,),
    masses: Sequence[float | None] = (None,),
) -> list[EvalJob]:
    """Every combination, in the order tables and JSON list them: controller, grade, mass, cycle."""
    return [
        EvalJob(c, cyc, g, m) for c in controllers for g in grades for m in masses for cyc in cycles
    ]


def check_grid(jobs: Sequence[EvalJob], settings: EvalSettings) -> None:
    """Load every cycle and grade file and resolve every controller once, before any run, so a
    bad input fails the whole command up front with its own message (not one task later)."""
    nominal = settings.nominal_params()
    for cyc in dict.fromkeys(j.cycle for j in jobs):
        load_cycle(cyc)
    for grade in dict.fromkeys(j.grade for j in jobs if j.grade is not None):
        load_grade_profile(grade)
    for mass in dict.fromkeys(j.mass_kg for j in jobs if j.mass_kg is not None):
        plant_params(nominal, mass)
    for controller in dict.fromkeys(j.controller for j in jobs):
        if controller == "dp":
            continue
        if controller != "baseline" and check_policy(controller) is not None:
            continue  # an ONNX file, verified; each run loads it
        suffix = Path(controller).suffix.lower()
        if suffix in POLICY_FILE_LOADERS:
            if not Path(controller).is_file():
                raise PolicyError(f"{controller}: no such policy file")
            continue  # loaded by the run itself (a file is read once per run, not here)
        make_policy(controller, nominal)


def plant_params(nominal: PlantParams, mass_kg: float | None) -> PlantParams:
    """The plant's parameters: the nominal ones with another vehicle mass (None: nominal)."""
    if mass_kg is None:
        return nominal
    if not (math.isfinite(mass_kg) and 1000.0 <= mass_kg <= 60000.0):
        raise ValueError(f"--mass {mass_kg:g}: a truck weighs 1000-60000 kg")
    vehicle = dataclasses.replace(nominal.vehicle, mass_kg=float(mass_kg))
    return dataclasses.replace(nominal, vehicle=vehicle)


def run_job(job: EvalJob, settings: EvalSettings) -> RunResult:
    """One grid cell, from its description alone (serial loop and Ray task run this)."""
    nominal = settings.nominal_params()
    params = plant_params(nominal, job.mass_kg)
    grade = load_grade_profile(job.grade) if job.grade is not None else None
    cyc = load_cycle(job.cycle)
    if job.controller == "dp":
        res = run_dp(cyc, params, grade=grade, shift_cost_g=settings.dp_shift_cost_g)
    elif job.controller != "baseline" and (policy_file := check_policy(job.controller)):
        res = run_policy_file(str(policy_file), cyc, params, grade=grade, runtime=settings.runtime)
    else:
        res = run_policy(make_policy(job.controller, nominal), cyc, params, grade=grade)
    if not settings.keep_trace:
        res.trace = None
    return res


def run_grid_serial(jobs: Sequence[EvalJob], settings: EvalSettings) -> list[RunResult]:
    """Every job in this process, in order."""
    return [run_job(j, settings) for j in jobs]


def group_by_variant(
    jobs: Sequence[EvalJob], results: Sequence[RunResult]
) -> list[tuple[EvalJob, list[RunResult]]]:
    """(first job, results) per (controller, grade, mass), in grid order."""
    groups: dict[tuple, tuple[EvalJob, list[RunResult]]] = {}
    for job, res in zip(jobs, results, strict=True):
        groups.setdefault(job.variant, (job, []))[1].append(res)
    return list(groups.values())


def reference_jobs(jobs: Sequence[EvalJob]) -> list[EvalJob]:
    """Baseline runs the ``vs base`` column needs that the grid does not already hold: the
    baseline on the same cycle, road and mass as each other controller's run."""
    have = {(j.cycle, j.grade, j.mass_kg) for j in jobs if j.controller == "baseline"}
    refs: dict[tuple, EvalJob] = {}
    for j in jobs:
        key = (j.cycle, j.grade, j.mass_kg)
        if j.controller != "baseline" and key not in have:
            refs.setdefault(key, EvalJob("baseline", j.cycle, j.grade, j.mass_kg))
    return list(refs.values())


BaselineLookup = dict[tuple[str, str | None, float | None], RunResult]


def baseline_lookup(jobs: Sequence[EvalJob], results: Sequence[RunResult]) -> BaselineLookup:
    """(cycle, grade, mass) -> the baseline's run there."""
    return {
        (j.cycle, j.grade, j.mass_kg): r
        for j, r in zip(jobs, results, strict=True)
        if j.controller == "baseline"
    }


def _baselines_of(
    job: EvalJob, jobs: Sequence[EvalJob], lookup: BaselineLookup | None
) -> list[RunResult] | None:
    if lookup is None or job.controller == "baseline":
        return None
    return [lookup[(j.cycle, j.grade, j.mass_kg)] for j in jobs if j.variant == job.variant]


def _grade_label(grade: str | None) -> str | None:
    return None if grade is None else Path(grade).stem


def grid_to_json(
    jobs: Sequence[EvalJob],
    results: Sequence[RunResult],
    settings: EvalSettings,
    baselines: BaselineLookup | None = None,
) -> dict:
    """The JSON document of the module docstring (one variant: the plain per-controller one)."""
    params = settings.nominal_params()
    groups = group_by_variant(jobs, results)
    varied = any(j.grade is not None or j.mass_kg is not None for j in jobs)
    docs = []
    for job, res in groups:
        doc = results_to_json(job.controller, params, res)
        base = _baselines_of(job, jobs, baselines)
        if base is not None:
            for entry, b in zip(doc["cycles"].values(), base):
                entry["mpg_pct_vs_baseline"] = _finite_or_none(
                    mpg_gain_pct(entry["mpg"] or math.nan, b.metrics.mpg)
                )
        if varied:
            doc = {
                "controller": doc["controller"],
                "control_period_s": doc["control_period_s"],
                "grade": _grade_label(job.grade),
                "mass_kg": job.mass_kg,
                "cycles": doc["cycles"],
            }
        docs.append(doc)
    if len(docs) == 1:
        return docs[0]
    return {"control_period_s": params.control_period_s, "runs": docs}


def grid_tables(
    jobs: Sequence[EvalJob],
    results: Sequence[RunResult],
    baselines: BaselineLookup | None = None,
) -> str:
    """One table per (controller, grade, mass)."""
    parts = []
    for job, res in group_by_variant(jobs, results):
        text = format_table(job.controller, res, _baselines_of(job, jobs, baselines))
        extra = []
        if job.grade is not None:
            extra.append(f"grade: {_grade_label(job.grade)}")
        if job.mass_kg is not None:
            extra.append(f"mass: {job.mass_kg:g} kg")
        if extra:
            first, rest = text.split("\n", 1)
            text = f"{first}  " + "  ".join(extra) + "\n" + rest
        parts.append(text)
    return "\n\n".join(parts)


def trace_name(job: EvalJob, res: RunResult) -> str:
    """File name of one run's trace: ``<controller>_<cycle>[_g<grade>][_m<kg>].npz``."""
    name = f"{Path(job.controller).stem}_{res.cycle}"
    if job.grade is not None:
        name += f"_g{_grade_label(job.grade)}"
    if job.mass_kg is not None:
        name += f"_m{job.mass_kg:g}"
    return name + ".npz"


def _grade_values(values: list[str] | None) -> list[str | None]:
    return [None if v == "flat" else v for v in (values or ["flat"])]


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


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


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


GridRunner = Callable[[Sequence[EvalJob], EvalSettings], list[RunResult]]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift evaluate``; returns the exit code."""
    args = build_parser().parse_args(argv)
    settings = EvalSettings(
        control_period_s=args.control_period,
        dp_shift_cost_g=args.dp_shift_cost,
        keep_trace=args.traces is not None,
        runtime=args.runtime,
    )
    try:
        controllers = list(dict.fromkeys(args.controller or ["baseline"]))
        jobs = plan_grid(
            controllers,
            _cycle_list(args.cycle),
            _grade_values(args.grade),
            list(dict.fromkeys(args.mass or [None])),
        )
        check_grid(jobs, settings)
        runner: GridRunner = run_grid_serial
        if args.ray:
            from ecoshift.scale.evaluate import ray_runner

            runner = ray_runner(args.address, args.num_cpus)
        refs = reference_jobs(jobs)  # run with the grid (in parallel on Ray), not printed
        everything = runner([*jobs, *refs], settings)
        results = everything[: len(jobs)]
        baselines = baseline_lookup([*jobs, *refs], everything)
    except (CycleError, GradeProfileError, PolicyError, ValueError, RuntimeError) as exc:
        print(f"ecoshift evaluate: {exc}", file=sys.stderr)
        return 2
    print(grid_tables(jobs, results, baselines))
    if args.traces:
        args.traces.mkdir(parents=True, exist_ok=True)
        for job, r in zip(jobs, results):
            if r.trace is not None:
                np.savez_compressed(args.traces / trace_name(job, r), **r.trace)
    if args.json:
        doc = grid_to_json(jobs, results, settings, baselines)
        for run in doc.get("runs", [doc]):
            missing = [k for k in JSON_KEYS for e in run["cycles"].values() if k not in e]
            assert not missing, missing
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
