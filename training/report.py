"""The Table 2 report: baseline, DP-oracle shifting, RL A and RL B on the evaluation cycles.

    ecoshift report --out reports/table2 [--cycle NAME_OR_CSV ...]
                    [--policy-a policies/rl_a.onnx] [--policy-b policies/rl_b.onnx]

Everything runs in process, one truck, no lead randomisation, collisions counted (the run drives
on). The baseline and the DP oracle run through ``plant_sim.rollout``; the policy files run
through ``plant_sim.evaluate.run_policy_file`` — the code ``ecoshift evaluate --controller P.onnx``
uses: :class:`controller.policy.OnnxPolicy` (manifest and SHA-256 verified, deterministic: mean
torque, most probable gear), the actuation split, the supervisor (``paper`` limits) and the codec,
i.e. exactly what the controller process does on the bus.

Writes into ``--out``:

* ``table2.md`` — per cycle, one row per controller: MPG, % vs baseline, accel RMSE, shifts,
  collisions (plus fuel, min gap, mean engine speed, BSFC), and the paper's Table 2 beside it;
* ``table2.json`` — the same numbers (non-finite values as null), the policies' SHA-256 and
  provenance, and the command;
* ``traces_<cycle>.png`` — speed, gear and wheel-torque traces of every controller (paper Fig. 3);
* ``bsfc_<cycle>.png`` — engine operating points on the BSFC map, one panel per controller
  (paper Fig. 4).

The default cycles are the paper's: ``ftp_hudds`` (training), ``artemis_urban``,
``artemis_road`` and ``wltc3``; ``--cycle`` replaces them (repeatable; ``--cycle`` values are
shipped names or ``time_s,speed_mps`` CSV paths). :func:`build_report` is the library entry the
``evaluate --report DIR`` flag can call.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_CYCLES",
    "PAPER_TABLE2",
    "ReportRow",
    "build_parser",
    "build_report",
    "main",
]

DEFAULT_CYCLES = ("ftp_hudds", "artemis_urban", "artemis_road", "wltc3")
"""The paper's Table 2 cycles (Artemis Road added: the paper evaluated it but printed no row)."""

PAPER_TABLE2: dict[str, dict[str, dict[str, float]]] = {
    "ftp_hudds": {
        "baseline": {"mpg": 7.02, "accel_rmse": 0.34, "shifts": 466},
        "rl_a": {"mpg_pct": 12.8, "accel_rmse": 0.35, "shifts": 566},
        "rl_b": {"mpg_pct": 8.23, "accel_rmse": 0.13, "shifts": 408},
    },
    "artemis_urban": {
        "baseline": {"mpg": 5.65, "accel_rmse": 0.38, "shifts": 482},
        "rl_a": {"mpg_pct": 11.1, "accel_rmse": 0.45, "shifts": 676},
        "rl_b": {"mpg_pct": 7.69, "accel_rmse": 0.13, "shifts": 456},
    },
    "wltc3": {
        "baseline": {"mpg": 7.3, "accel_rmse": 0.34, "shifts": 322},
        "rl_a": {"mpg_pct": 8.26, "accel_rmse": 0.30, "shifts": 389},
        "rl_b": {"mpg_pct": 8.2, "accel_rmse": 0.11, "shifts": 195},
    },
}
"""Kerbel et al., Table 2 (the paper's WLTP row is compared with our ``wltc3``)."""

CONTROLLER_LABELS = {
    "baseline": "Baseline",
    "dp": "DP-oracle shifting",
    "rl_a": "RL A",
    "rl_b": "RL B",
}
_COLOURS = {"baseline": "black", "dp": "tab:gray", "rl_a": "tab:blue", "rl_b": "tab:orange"}


@dataclass(frozen=True)
class ReportRow:
    """One controller on one cycle."""

    controller: str
    """Key: baseline, dp, rl_a, rl_b."""
    cycle: str
    mpg: float
    mpg_pct_vs_baseline: float
    accel_rmse: float
    shifts: int
    collisions: int
    fuel_kg: float
    min_gap_m: float
    mean_engine_speed_rpm: float
    bsfc_g_per_kwh: float
    wall_time_s: float

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in self.__dict__.items():
            out[k] = None if isinstance(v, float) and not math.isfinite(v) else v
        return out


def _policy_info(path: Path) -> dict[str, Any]:
    from controller.policy import OnnxPolicy

    pol = OnnxPolicy(path)
    return {
        "path": str(path),
        "sha256": pol.sha256,
        "reward_set": pol.metadata.get("reward_set"),
        "provenance": pol.metadata.get("provenance"),
    }


def build_report(
    out_dir: str | Path,
    cycles: list[str] | tuple[str, ...] = DEFAULT_CYCLES,
    policies: dict[str, str | Path] | None = None,
    *,
    include_dp: bool = True,
    command: str = "",
    progress: bool = True,
) -> dict[str, Any]:
    """Run every controller on every cycle, write table2.md/json and the PNGs; return the JSON.

    ``policies`` maps ``rl_a``/``rl_b`` (or any other key) to a policy file; each is loaded with
    :class:`controller.policy.OnnxPolicy`, so an unverified file is an error, never a silent skip.
    """
    from tqdm import tqdm

    from controller.policy import OnnxPolicy
    from plant_sim.cycles import load_cycle
    from plant_sim.evaluate import run_policy_file
    from plant_sim.params import PlantParams
    from plant_sim.rollout import make_policy, run_dp, run_policy

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = PlantParams()
    loaded = [load_cycle(c) for c in cycles]  # validate every cycle before any work
    policies = dict(policies or {})
    pol_objs = {k: OnnxPolicy(Path(p)) for k, p in policies.items()}
    controllers = ["baseline"] + (["dp"] if include_dp else []) + list(pol_objs)
    results: dict[str, dict[str, Any]] = {}
    rows: dict[str, dict[str, ReportRow]] = {}
    jobs = [(c, k) for c in loaded for k in controllers]
    bar = tqdm(jobs, desc="report", unit="run", disable=not progress)
    for cyc, key in bar:
        bar.set_postfix(cycle=cyc.name, controller=key)
        if key == "baseline":
            res = run_policy(make_policy("baseline", params), cyc, params)
        elif key == "dp":
            res = run_dp(cyc, params)
        else:
            # the policy file through the controller's own chain, as `ecoshift evaluate` runs it
            res = run_policy_file(str(policies[key]), cyc)
        results.setdefault(cyc.name, {})[key] = res
    bar.close()
    for cyc in loaded:
        base = results[cyc.name]["baseline"].metrics.mpg
        rows[cyc.name] = {}
        for key in controllers:
            res = results[cyc.name][key]
            m = res.metrics
            rows[cyc.name][key] = ReportRow(
                controller=key,
                cycle=cyc.name,
                mpg=float(m.mpg),
                mpg_pct_vs_baseline=float(100.0 * (m.mpg / base - 1.0)),
                accel_rmse=float(m.accel_rmse),
                shifts=int(m.shifts),
                collisions=int(m.collisions),
                fuel_kg=float(m.fuel_kg),
                min_gap_m=float(m.min_gap_m),
                mean_engine_speed_rpm=float(res.operating_points.get("mean_engine_speed_rpm", 0)),
                bsfc_g_per_kwh=float(res.operating_points.get("bsfc_g_per_kwh", math.nan)),
                wall_time_s=float(res.wall_time_s),
            )
        _plot_traces(out / f"traces_{cyc.name}.png", cyc.name, results[cyc.name])
        _plot_bsfc(out / f"bsfc_{cyc.name}.png", cyc.name, results[cyc.name])

    doc = {
        "command": command,
        "generated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "control_period_s": params.control_period_s,
        "controllers": controllers,
        "policies": {k: _policy_info(Path(p)) for k, p in policies.items()},
        "cycles": {c: {k: r.to_json() for k, r in rs.items()} for c, rs in rows.items()},
        "paper_table2": PAPER_TABLE2,
    }
    (out / "table2.json").write_text(
        json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    (out / "table2.md").write_text(_markdown(doc, rows), encoding="utf-8")
    return doc


def _label(key: str) -> str:
    return CONTROLLER_LABELS.get(key, key)


def _markdown(doc: dict[str, Any], rows: dict[str, dict[str, ReportRow]]) -> str:
    lines = ["# Table 2: controller comparison (in-process evaluation)", ""]
    if doc["command"]:
        lines += [f"Command: `{doc['command']}`", ""]
    lines += [
        f"Generated {doc['generated_utc']}; control period {doc['control_period_s']} s; one "
        "truck, no lead randomisation, deterministic policies (mean torque, most probable gear).",
        "",
    ]
    for key, info in doc["policies"].items():
        prov = info.get("provenance") or {}
        lines.append(
            f"- **{_label(key)}**: `{info['path']}` sha256 `{info['sha256'][:16]}…`, reward set "
            f"{info.get('reward_set')}, trained by `{prov.get('command', '?')}` (seed "
            f"{prov.get('seed', '?')}, commit {prov.get('git_commit', '?')}); picked at learner "
            f"update {prov.get('learner_updates', '?')}, "
            f"{float(prov.get('wall_time_s', math.nan)) / 60:.1f} min into the run with "
            f"{prov.get('training_cycles', '?')} whole training cycles done"
        )
    lines.append("")
    for cycle, rs in rows.items():
        lines += [
            f"## {cycle}",
            "",
            "| controller | MPG | % vs baseline | accel RMSE (m/s²) | shifts | collisions "
            "| fuel (kg) | min gap (m) | mean engine speed (rpm) | BSFC (g/kWh) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for key, r in rs.items():
            pct = "—" if key == "baseline" else f"{r.mpg_pct_vs_baseline:+.2f} %"
            lines.append(
                f"| {_label(key)} | {r.mpg:.3f} | {pct} | {r.accel_rmse:.3f} | {r.shifts} | "
                f"{r.collisions} | {r.fuel_kg:.3f} | {r.min_gap_m:.2f} | "
                f"{r.mean_engine_speed_rpm:.0f} | {r.bsfc_g_per_kwh:.1f} |"
            )
        paper = PAPER_TABLE2.get(cycle)
        if paper:
            b = paper["baseline"]
            lines += [
                "",
                f"Paper (Kerbel et al., Table 2): baseline {b['mpg']} MPG, RMSE "
                f"{b['accel_rmse']}, {b['shifts']} shifts; RL A {paper['rl_a']['mpg_pct']:+} %, "
                f"RMSE {paper['rl_a']['accel_rmse']}, {paper['rl_a']['shifts']} shifts; RL B "
                f"{paper['rl_b']['mpg_pct']:+} %, RMSE {paper['rl_b']['accel_rmse']}, "
                f"{paper['rl_b']['shifts']} shifts.",
            ]
        lines += ["", f"![traces](traces_{cycle}.png) ![bsfc](bsfc_{cycle}.png)", ""]
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_traces(path: Path, cycle: str, results: dict[str, Any]) -> None:
    """Speed, selected gear and commanded wheel torque against time (paper Fig. 3)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    for key, res in results.items():
        tr = res.trace
        if tr is None:
            continue
        c = _COLOURS.get(key)
        lw = 0.9 if key == "baseline" else 0.7
        axes[0].plot(tr["time_s"], tr["speed_mps"] * 3.6, color=c, lw=lw, label=_label(key))
        axes[1].step(tr["time_s"], tr["selected_gear"], where="post", color=c, lw=lw)
        axes[2].plot(tr["time_s"], tr["wheel_torque_cmd_nm"] / 1000.0, color=c, lw=lw)
    first = next(iter(results.values())).trace
    if first is not None:
        axes[0].plot(
            first["time_s"],
            first["lead_speed_mps"] * 3.6,
            color="tab:green",
            lw=0.6,
            ls=":",
            label="lead (cycle)",
        )
    axes[0].set_ylabel("speed [km/h]")
    axes[1].set_ylabel("gear [-]")
    axes[2].set_ylabel("wheel torque cmd [kN·m]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=5)
    fig.suptitle(f"{cycle}: speed, gear and torque traces")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bsfc(path: Path, cycle: str, results: dict[str, Any]) -> None:
    """Engine operating points (under load) over BSFC contours and the full-load curve (Fig. 4)."""
    from controller.engine_map import load_engine_map

    plt = _plt()
    emap = load_engine_map()
    speeds = np.linspace(emap.idle_speed_rpm, emap.max_curve_speed_rpm, 120)
    fl = emap.full_load_torque_nm(speeds)
    torques = np.linspace(1.0, float(fl.max()), 120)
    s_grid, t_grid = np.meshgrid(speeds, torques)
    bsfc = emap.bsfc_g_per_kwh(s_grid, t_grid)
    bsfc = np.where(t_grid <= emap.full_load_torque_nm(s_grid), bsfc, np.nan)
    keys = [k for k in results if results[k].trace is not None]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 4), sharey=True, squeeze=False)
    levels = [190, 195, 200, 205, 210, 220, 230, 250, 280, 320, 400]
    for ax, key in zip(axes[0], keys):
        tr = results[key].trace
        cs = ax.contour(s_grid, t_grid, bsfc, levels=levels, colors="gray", linewidths=0.6)
        ax.clabel(cs, fontsize=6, fmt="%d")
        ax.plot(speeds, fl, color="black", lw=1.0)
        load = tr["engine_torque_nm"] > 0
        ax.scatter(
            tr["engine_speed_rpm"][load],
            tr["engine_torque_nm"][load],
            s=1,
            alpha=0.15,
            color=_COLOURS.get(key, "tab:red"),
        )
        ops = results[key].operating_points
        ax.set_title(
            f"{_label(key)}: {ops.get('mean_engine_speed_rpm', math.nan):.0f} rpm mean, "
            f"{ops.get('bsfc_g_per_kwh', math.nan):.0f} g/kWh",
            fontsize=9,
        )
        ax.set_xlabel("engine speed [rpm]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("engine torque [N·m]")
    fig.suptitle(f"{cycle}: engine operating points on the BSFC map [g/kWh]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    """The ``report`` argument parser."""
    p = argparse.ArgumentParser(
        prog="ecoshift report",
        description="Table 2: baseline, DP-oracle shifting and the RL policies on drive cycles "
        "(Markdown + JSON + PNG traces and BSFC plots).",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--cycle",
        action="append",
        metavar="NAME_OR_CSV",
        help="cycle name or time_s,speed_mps CSV, repeatable "
        f"(default: {' '.join(DEFAULT_CYCLES)})",
    )
    p.add_argument(
        "--policy-a",
        type=Path,
        default=None,
        help="RL A policy file (default: the shipped policies/rl_a.onnx)",
    )
    p.add_argument(
        "--policy-b",
        type=Path,
        default=None,
        help="RL B policy file (default: the shipped policies/rl_b.onnx)",
    )
    p.add_argument("--no-dp", action="store_true", help="leave out the DP-oracle row")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift report``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from controller.policy import PolicyError, check_policy_file, resolve_policy_path
    from plant_sim.cycles import CycleError, load_cycle

    try:
        for c in args.cycle or DEFAULT_CYCLES:  # every input is checked before any run
            load_cycle(c)
    except CycleError as exc:
        print(f"ecoshift report: error: {exc}", file=sys.stderr)
        return 2
    policies: dict[str, Path] = {}
    for key, given in (("rl_a", args.policy_a), ("rl_b", args.policy_b)):
        # the shipped files are found wherever the command runs (one rule with demo/evaluate)
        path = resolve_policy_path(given if given is not None else f"{key}.onnx")
        if given is None and not path.is_file():
            print(f"ecoshift report: note: no shipped {key}.onnx, leaving out {_label(key)}",
                  file=sys.stderr)  # fmt: skip
            continue
        try:
            policies[key] = check_policy_file(path)  # refused before anything runs
        except PolicyError as exc:
            print(f"ecoshift report: error: {exc}", file=sys.stderr)
            return 2
    try:
        doc = build_report(
            args.out,
            args.cycle or DEFAULT_CYCLES,
            policies,
            include_dp=not args.no_dp,
            command=shlex.join(["ecoshift", "report", *argv]),
            progress=not args.no_progress,
        )
    except (CycleError, PolicyError, ValueError) as exc:
        print(f"ecoshift report: error: {exc}", file=sys.stderr)
        return 2
    for cycle, rs in doc["cycles"].items():
        for key, r in rs.items():
            pct = "" if key == "baseline" else f" ({r['mpg_pct_vs_baseline']:+.2f} %)"
            print(
                f"{cycle:<16} {_label(key):<20} MPG {r['mpg']:.3f}{pct}  RMSE "
                f"{r['accel_rmse']:.3f}  shifts {r['shifts']}  collisions {r['collisions']}"
            )
    print(f"wrote {Path(args.out) / 'table2.md'} and table2.json, traces_*.png, bsfc_*.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
