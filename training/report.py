"""The Table 2 report: baseline, DP-oracle shifting, RL A and RL B on the evaluation cycles.

    ecoshift report --out reports/table2 [--cycle NAME_OR_CSV ...]
                    [--policy-a policies/rl_a.onnx] [--policy-b policies/rl_b.onnx]
                    [--policy-a-plus policies/rl_a_plus.onnx]
                    [--seeds-a P.onnx ...] [--seeds-b P.onnx ...] [--shift-costs Q ...]

Everything runs in process, one truck, no lead randomisation, collisions counted (the run drives
on). The baseline and the DP oracle run through ``plant_sim.rollout``; the policy files run
through ``plant_sim.evaluate.run_policy_file`` — the code ``ecoshift evaluate --controller P.onnx``
uses: :class:`controller.policy.OnnxPolicy` (manifest and SHA-256 verified, deterministic: mean
torque, most probable gear), the actuation split, the supervisor (``paper`` limits) and the codec,
i.e. exactly what the controller process does on the bus.

Writes into ``--out``:

* ``table2.md`` — per cycle, one row per controller: MPG, % vs baseline, the share of the
  headroom it captured, accel RMSE, shifts, collisions (plus fuel, min gap, mean engine speed,
  BSFC), and the paper's Table 2 beside it; a headroom table (per cycle the baseline, the
  same-motion ceiling and each controller's share of the gap between them); the baseline's q_c
  sweep; the seed spread (mean, min, max gain of each family's seed files);
* ``table2.json`` — the same numbers (non-finite values as null) under ``cycles``,
  ``ceilings``, ``baseline_sweep`` and ``seeds``, the policies' SHA-256 and provenance, and the
  command;
* ``pareto.png`` — MPG gain against accel RMSE, one panel per cycle, marker area by shifts: the
  baseline's q_c family as a line, the DP oracle, the policy files, and each seed family's mean
  with min/max error bars;
* ``traces_<cycle>.png`` — speed, gear and wheel-torque traces of every controller (paper Fig. 3);
* ``bsfc_<cycle>.png`` — engine operating points on the BSFC map, one panel per controller
  (paper Fig. 4).

The default cycles are the paper's: ``ftp_hudds`` (training), ``artemis_urban``,
``artemis_road`` and ``wltc3``; ``--cycle`` replaces them (repeatable; ``--cycle`` values are
shipped names or ``time_s,speed_mps`` CSV paths). :func:`build_report` is the library entry the
``evaluate --report DIR`` flag can call.

**Same-motion ceiling** (``plant_sim.fuel_budget.same_motion_ceiling_of_run``): the MPG if
every kWh of the baseline's positive engine work were made at the map's best BSFC, plus the
standstill idle fuel — the most a policy that keeps the baseline's motion could reach. The
**headroom share** of a controller is 100 (MPG − MPG_base) / (MPG_ceiling − MPG_base).

**Baseline family** (``plant_sim.baseline_sweep``): the baseline re-run with each shift cost q_c
of ``--shift-costs`` (default 0, 0.04, 0.08, 0.16, 0.32, 0.64 g/s; 0.08 is the shipped
baseline), all values in one batched run per cycle. **Seeds**: ``--seeds-a``/``--seeds-b`` (by
default ``policies/seeds/rl_a_seed*.onnx`` / ``rl_b_seed*.onnx`` if there are any) run through
the same controller chain as the shipped files; the report gives every seed's row and the
mean, min and max of gain, RMSE and shifts per cycle (the figure's error bars are min/max).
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

from controller.baseline import BaselineConfig
from plant_sim.baseline_sweep import DEFAULT_SHIFT_COSTS_GPS
from plant_sim.fuel_budget import headroom_share_pct

__all__ = [
    "DEFAULT_CYCLES",
    "PAPER_TABLE2",
    "SEED_FAMILIES",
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
    "rl_a_plus": "RL A+",
}
_COLOURS = {
    "baseline": "black",
    "dp": "tab:gray",
    "rl_a": "tab:blue",
    "rl_b": "tab:orange",
    "rl_a_plus": "tab:purple",
}

SEED_FAMILIES = {"rl_a": "policies/seeds/rl_a_seed*.onnx", "rl_b": "policies/seeds/rl_b_seed*.onnx"}
"""Default seed files of each family (glob, relative to the working directory)."""

SPREAD_METRICS = ("mpg_pct_vs_baseline", "accel_rmse", "shifts", "headroom_share_pct")
"""Per-seed numbers whose mean/min/max the report gives."""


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
    headroom_share_pct: float = math.nan
    """Share of the baseline→same-motion-ceiling MPG gap captured, in %."""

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


def _json_num(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _row(key: str, cycle: str, res: Any, base_mpg: float, ceiling_mpg: float) -> ReportRow:
    m = res.metrics
    return ReportRow(
        controller=key,
        cycle=cycle,
        mpg=float(m.mpg),
        mpg_pct_vs_baseline=float(100.0 * (m.mpg / base_mpg - 1.0)),
        accel_rmse=float(m.accel_rmse),
        shifts=int(m.shifts),
        collisions=int(m.collisions),
        fuel_kg=float(m.fuel_kg),
        min_gap_m=float(m.min_gap_m),
        mean_engine_speed_rpm=float(res.operating_points.get("mean_engine_speed_rpm", 0)),
        bsfc_g_per_kwh=float(res.operating_points.get("bsfc_g_per_kwh", math.nan)),
        wall_time_s=float(res.wall_time_s),
        headroom_share_pct=float(headroom_share_pct(m.mpg, base_mpg, ceiling_mpg)),
    )


def _sweep_row(point: Any, base_mpg: float, ceiling_mpg: float) -> dict[str, Any]:
    m = point.metrics
    return {
        "shift_cost_gps": point.shift_cost_gps,
        "mpg": float(m.mpg),
        "mpg_pct_vs_baseline": float(100.0 * (m.mpg / base_mpg - 1.0)),
        "headroom_share_pct": _json_num(float(headroom_share_pct(m.mpg, base_mpg, ceiling_mpg))),
        "accel_rmse": float(m.accel_rmse),
        "shifts": int(m.shifts),
        "collisions": int(m.collisions),
        "fuel_kg": float(m.fuel_kg),
        "min_gap_m": _json_num(float(m.min_gap_m)),
        "batch_wall_time_s": float(point.wall_time_s),
    }


def spread(values: list[float]) -> dict[str, float | None]:
    """Mean, min and max of the finite values (None where there are none)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "min": None, "max": None, "n": 0}
    return {"mean": float(np.mean(v)), "min": min(v), "max": max(v), "n": len(v)}


def _load_policy(path: Path, what: str) -> Any:
    from controller.policy import OnnxPolicy, PolicyError

    try:
        return OnnxPolicy(path)
    except PolicyError as exc:
        msg = str(exc)
        raise PolicyError(msg if msg.startswith(f"{what}: ") else f"{what}: {msg}") from exc


def build_report(
    out_dir: str | Path,
    cycles: list[str] | tuple[str, ...] = DEFAULT_CYCLES,
    policies: dict[str, str | Path] | None = None,
    *,
    include_dp: bool = True,
    seeds: dict[str, list[str | Path]] | None = None,
    shift_costs_gps: tuple[float, ...] | list[float] | None = DEFAULT_SHIFT_COSTS_GPS,
    command: str = "",
    progress: bool = True,
) -> dict[str, Any]:
    """Run every controller on every cycle, write table2.md/json and the PNGs; return the JSON.

    ``policies`` maps ``rl_a``/``rl_b``/``rl_a_plus`` (or any other key) to a policy file;
    ``seeds`` maps a family key (``rl_a``, ``rl_b``) to its seed files. Every file is loaded
    with :class:`controller.policy.OnnxPolicy` before any run, so a missing or unverified file
    is an error naming it, never a silent skip. ``shift_costs_gps`` is the baseline's q_c sweep
    (empty or None: no sweep).
    """
    from tqdm import tqdm

    from controller.engine_map import load_engine_map
    from plant_sim.baseline_sweep import run_shift_cost_sweep
    from plant_sim.cycles import load_cycle
    from plant_sim.evaluate import run_policy_file
    from plant_sim.fuel_budget import best_bsfc, same_motion_ceiling_of_run
    from plant_sim.params import PlantParams
    from plant_sim.rollout import make_policy, run_dp, run_policy

    params = PlantParams()
    loaded = [load_cycle(c) for c in cycles]  # validate every cycle before any work
    policies = {k: Path(p) for k, p in (policies or {}).items()}
    seeds = {k: [Path(p) for p in ps] for k, ps in (seeds or {}).items() if ps}
    costs = tuple(float(q) for q in (shift_costs_gps or ()))
    for q in costs:
        if not (math.isfinite(q) and q >= 0):
            raise ValueError(f"shift cost q_c must be a finite number >= 0 g/s, got {q!r}")
    for k, p in policies.items():
        _load_policy(p, f"{_label(k)} policy")
    seed_objs = {
        fam: [_load_policy(p, f"{_label(fam)} seed policy") for p in ps]
        for fam, ps in seeds.items()
    }
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    controllers = ["baseline"] + (["dp"] if include_dp else []) + list(policies)
    results: dict[str, dict[str, Any]] = {}
    sweeps: dict[str, list[Any]] = {}
    seed_results: dict[str, dict[str, list[Any]]] = {}
    jobs: list[tuple[Any, str, Any]] = []
    for cyc in loaded:
        jobs += [(cyc, key, None) for key in controllers]
        if costs:
            jobs.append((cyc, "q_c sweep", None))
        jobs += [(cyc, f"{fam} seeds", p) for fam, ps in seeds.items() for p in ps]
    bar = tqdm(jobs, desc="report", unit="run", disable=not progress)
    for cyc, key, path in bar:
        bar.set_postfix(cycle=cyc.name, controller=key if path is None else Path(path).stem)
        if key == "baseline":
            results.setdefault(cyc.name, {})[key] = run_policy(
                make_policy("baseline", params), cyc, params
            )
        elif key == "dp":
            results.setdefault(cyc.name, {})[key] = run_dp(cyc, params)
        elif key == "q_c sweep":
            sweeps[cyc.name] = run_shift_cost_sweep(cyc, params, costs)
        elif path is not None:
            fam = key.removesuffix(" seeds")
            res = run_policy_file(str(path), cyc)
            seed_results.setdefault(cyc.name, {}).setdefault(fam, []).append(res)
        else:
            # the policy file through the controller's own chain, as `ecoshift evaluate` runs it
            results.setdefault(cyc.name, {})[key] = run_policy_file(str(policies[key]), cyc)
    bar.close()

    bsfc_min = best_bsfc(load_engine_map())[0]
    rows: dict[str, dict[str, ReportRow]] = {}
    ceilings: dict[str, Any] = {}
    sweep_rows: dict[str, list[dict[str, Any]]] = {}
    seed_doc: dict[str, Any] = {
        fam: {
            "error_bars": "min/max",
            "files": [
                {
                    "path": str(p),
                    "sha256": pol.sha256,
                    "seed": (pol.metadata.get("provenance") or {}).get("seed"),
                }
                for p, pol in zip(seeds[fam], objs)
            ],
            "cycles": {},
        }
        for fam, objs in seed_objs.items()
    }
    for cyc in loaded:
        base_res = results[cyc.name]["baseline"]
        base = base_res.metrics.mpg
        ceil = same_motion_ceiling_of_run(
            base_res.trace,
            base,
            params.control_period_s,
            params.vehicle.wheel_radius_m,
            load_engine_map(),
            bsfc_min_g_per_kwh=bsfc_min,
        )
        ceilings[cyc.name] = ceil
        rows[cyc.name] = {
            key: _row(key, cyc.name, results[cyc.name][key], base, ceil.mpg) for key in controllers
        }
        if cyc.name in sweeps:
            sweep_rows[cyc.name] = [_sweep_row(pt, base, ceil.mpg) for pt in sweeps[cyc.name]]
        for fam, runs in seed_results.get(cyc.name, {}).items():
            per_seed = []
            for p, res in zip(seeds[fam], runs):
                r = _row(f"{fam}_seed", cyc.name, res, base, ceil.mpg).to_json()
                r["path"] = str(p)
                per_seed.append(r)
            seed_doc[fam]["cycles"][cyc.name] = {
                "rows": per_seed,
                "spread": {m: spread([r[m] for r in per_seed]) for m in SPREAD_METRICS},
            }
        _plot_traces(out / f"traces_{cyc.name}.png", cyc.name, results[cyc.name])
        _plot_bsfc(out / f"bsfc_{cyc.name}.png", cyc.name, results[cyc.name])

    doc = {
        "command": command,
        "generated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "control_period_s": params.control_period_s,
        "controllers": controllers,
        "policies": {k: _policy_info(Path(p)) for k, p in policies.items()},
        "cycles": {c: {k: r.to_json() for k, r in rs.items()} for c, rs in rows.items()},
        "ceilings": {
            c: {k: _json_num(v) for k, v in ce.to_json().items() if k != "budget"}
            | {"budget": {k: _json_num(v) for k, v in ce.budget.to_json().items()}}
            for c, ce in ceilings.items()
        },
        "baseline_sweep": {
            "reference_shift_cost_gps": BaselineConfig().shift_cost_gps,
            "cycles": sweep_rows,
        },
        "seeds": seed_doc,
        "paper_table2": PAPER_TABLE2,
    }
    _plot_pareto(out / "pareto.png", doc)
    (out / "table2.json").write_text(
        json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    (out / "table2.md").write_text(_markdown(doc, rows), encoding="utf-8")
    return doc


def _label(key: str) -> str:
    return CONTROLLER_LABELS.get(key, key)


def _pct(v: float | None, digits: int = 2) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:+.{digits}f} %"


def _share(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "—"
    return f"{0.0 if abs(v) < 0.05 else v:.1f} %"  # no "-0.0 %"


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
    for fam, info in doc["seeds"].items():
        files = ", ".join(f"`{f['path']}` (seed {f.get('seed', '?')})" for f in info["files"])
        lines.append(f"- **{_label(fam)} seeds**: {files}")
    lines.append("")
    lines += _headroom_table(doc, rows)
    lines += _seed_table(doc)
    if any(doc["baseline_sweep"]["cycles"].values()) or doc["seeds"]:
        lines += [
            "![pareto](pareto.png)",
            "",
            "MPG gain against accel RMSE, marker area by shifts: the baseline's q_c family "
            "(line), the DP oracle and the policy files (points), seed families as mean with "
            "min/max error bars.",
            "",
        ]
    for cycle, rs in rows.items():
        lines += [
            f"## {cycle}",
            "",
            "| controller | MPG | % vs baseline | headroom captured | accel RMSE (m/s²) | shifts "
            "| collisions | fuel (kg) | min gap (m) | mean engine speed (rpm) | BSFC (g/kWh) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for key, r in rs.items():
            pct = "—" if key == "baseline" else _pct(r.mpg_pct_vs_baseline)
            share = "—" if key == "baseline" else _share(r.headroom_share_pct)
            lines.append(
                f"| {_label(key)} | {r.mpg:.3f} | {pct} | {share} | {r.accel_rmse:.3f} | "
                f"{r.shifts} | {r.collisions} | {r.fuel_kg:.3f} | {r.min_gap_m:.2f} | "
                f"{r.mean_engine_speed_rpm:.0f} | {r.bsfc_g_per_kwh:.1f} |"
            )
        ceil = doc["ceilings"][cycle]
        lines += [
            "",
            f"Same-motion ceiling: {ceil['mpg']:.3f} MPG ({_pct(ceil['gain_pct'])}): the "
            f"baseline's {ceil['budget']['positive_work_kwh']:.2f} kWh of engine work at the "
            f"map's best {ceil['best_bsfc_g_per_kwh']:.1f} g/kWh (it burns "
            f"{ceil['budget']['load_bsfc_g_per_kwh']:.1f} g/kWh under load) plus "
            f"{ceil['budget']['standstill_fuel_g']:.0f} g standstill idle.",
        ]
        sweep = doc["baseline_sweep"]["cycles"].get(cycle)
        if sweep:
            ref = doc["baseline_sweep"]["reference_shift_cost_gps"]
            lines += [
                "",
                f"Baseline family (shift cost q_c swept; the baseline row is q_c = {ref} g/s):",
                "",
                "| q_c (g/s) | MPG | % vs baseline | headroom captured | accel RMSE | shifts "
                "| collisions |",
                "|---:|---:|---:|---:|---:|---:|---:|",
            ]
            for p in sweep:
                lines.append(
                    f"| {p['shift_cost_gps']:g} | {p['mpg']:.3f} | "
                    f"{_pct(p['mpg_pct_vs_baseline'])} | {_share(p['headroom_share_pct'])} | "
                    f"{p['accel_rmse']:.3f} | {p['shifts']} | {p['collisions']} |"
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


def _headroom_table(doc: dict[str, Any], rows: dict[str, dict[str, ReportRow]]) -> list[str]:
    """Per cycle: baseline, same-motion ceiling, and each controller's share of the gap."""
    keys = [k for k in doc["controllers"] if k != "baseline"]
    lines = [
        "## Headroom: baseline → same-motion ceiling",
        "",
        "Ceiling: the baseline's engine work all at the map's best BSFC, plus its standstill "
        "idle. Captured = (MPG − MPG_base) / (MPG_ceiling − MPG_base).",
        "",
        "| cycle | baseline MPG | ceiling MPG | ceiling gain | "
        + " | ".join(f"{_label(k)} captured" for k in keys)
        + " |",
        "|---|---:|---:|---:|" + "---:|" * len(keys),
    ]
    for cycle, rs in rows.items():
        ceil = doc["ceilings"][cycle]
        shares = " | ".join(_share(rs[k].headroom_share_pct) for k in keys)
        lines.append(
            f"| {cycle} | {rs['baseline'].mpg:.3f} | {ceil['mpg']:.3f} | "
            f"{_pct(ceil['gain_pct'])} | {shares} |"
        )
    return [*lines, ""]


def _seed_table(doc: dict[str, Any]) -> list[str]:
    """Per cycle and family: mean, min and max MPG gain of the seed files (and RMSE, shifts)."""
    if not doc["seeds"]:
        return []
    lines = [
        "## Seed spread",
        "",
        "| cycle | policy | seeds | mean gain | min gain | max gain | accel RMSE mean [min, max] "
        "| shifts mean [min, max] |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    cycles = list(doc["cycles"])
    for cycle in cycles:
        for fam, info in doc["seeds"].items():
            entry = info["cycles"].get(cycle)
            if not entry:
                continue
            g = entry["spread"]["mpg_pct_vs_baseline"]
            r = entry["spread"]["accel_rmse"]
            s = entry["spread"]["shifts"]
            lines.append(
                f"| {cycle} | {_label(fam)} | {g['n']} | {_pct(g['mean'])} | {_pct(g['min'])} | "
                f"{_pct(g['max'])} | {r['mean']:.3f} [{r['min']:.3f}, {r['max']:.3f}] | "
                f"{s['mean']:.0f} [{s['min']:.0f}, {s['max']:.0f}] |"
            )
    return [*lines, ""]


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


def _one_digit(x: float) -> int:
    """``x`` rounded to one significant digit (legend marker sizes: 100, 300, 600 shifts)."""
    if x < 1:
        return 1
    mag = 10 ** math.floor(math.log10(x))
    return int(round(x / mag) * mag)


def _pareto_yscale(ax: Any, rows: dict, sweep: list, seeds: dict, cycle: str) -> None:
    """Symmetric-log gain axis when the q_c sweep reaches far beyond the other points.

    A large q_c costs several % of MPG while the policies sit within about 1 % of the
    baseline; on a linear axis they would share a sliver of the panel. The symlog axis is
    linear within ±1 % and logarithmic beyond, so both stay readable."""
    near = [r["mpg_pct_vs_baseline"] for r in rows.values()]
    for info in seeds.values():
        e = info["cycles"].get(cycle)
        if e:
            near += [e["spread"]["mpg_pct_vs_baseline"][k] for k in ("min", "max")]
    far = [p["mpg_pct_vs_baseline"] for p in sweep]
    span_near = max(1.0, max(near) - min(near))
    span_all = max([*near, *far]) - min([*near, *far])
    if span_all > 4.0 * span_near:
        from matplotlib.ticker import FixedLocator, FuncFormatter

        lo, hi = min([*near, *far]), max([*near, *far])
        ax.set_yscale("symlog", linthresh=1.0, linscale=1.5)
        candidates = (-100, -10, -5, -1, -0.5, 0, 0.5, 1, 5, 10, 100)
        ticks = {t for t in candidates if lo <= t <= hi}
        if 2 <= hi < 5:
            ticks.add(2)  # no +5 tick: +2 marks the logarithmic part
        if -5 < lo <= -2:
            ticks.add(-2)
        ticks = sorted(ticks)
        ax.yaxis.set_major_locator(FixedLocator(ticks))
        ax.yaxis.set_minor_locator(FixedLocator([]))
        ax.yaxis.set_major_formatter(
            FuncFormatter(lambda v, _pos: f"{v:+g}".replace("-", "\N{MINUS SIGN}") if v else "0")
        )
        tr = ax.yaxis.get_transform()  # pad by 8 % of the height as drawn, not in data units
        lo_t, hi_t = tr.transform([lo, hi])
        pad = 0.08 * (hi_t - lo_t)
        ax.set_ylim(*tr.inverted().transform([lo_t - pad, hi_t + pad]))
        ax.set_ylabel("MPG gain vs baseline [%] (linear in ±1 %)")


def _plot_pareto(path: Path, doc: dict[str, Any]) -> None:
    """MPG gain against accel RMSE per cycle, marker area by shifts (from the report's JSON).

    The baseline's q_c family is a connected line (its reference q_c filled), the DP oracle and
    the policy files are points, each seed family is its mean with min/max error bars in gain
    and RMSE."""
    plt = _plt()
    cycles = list(doc["cycles"])
    sweeps = doc["baseline_sweep"]["cycles"]
    ref_q = doc["baseline_sweep"]["reference_shift_cost_gps"]
    all_shifts = [r["shifts"] for rs in doc["cycles"].values() for r in rs.values()]
    all_shifts += [p["shifts"] for ps in sweeps.values() for p in ps]
    all_shifts += [
        r["shifts"]
        for info in doc["seeds"].values()
        for e in info["cycles"].values()
        for r in e["rows"]
    ]
    top = max([1, *all_shifts])

    def area(shifts: float) -> float:
        return 15.0 + 300.0 * float(shifts) / top

    ncols = min(len(cycles), 2)
    nrows = math.ceil(len(cycles) / ncols)
    legend_w = 3.0  # inches right of the panels
    fig_w = 6.0 * ncols + legend_w
    fig, axes = plt.subplots(nrows, ncols, figsize=(fig_w, 4.4 * nrows + 0.6), squeeze=False)
    handles: dict[str, Any] = {}
    for ax, cycle in zip(axes.flat, cycles):
        rows = doc["cycles"][cycle]
        sweep = sweeps.get(cycle) or []
        if sweep:
            xs = [p["accel_rmse"] for p in sweep]
            ys = [p["mpg_pct_vs_baseline"] for p in sweep]
            ax.plot(xs, ys, color="black", lw=0.9, zorder=1)
            h = ax.scatter(
                xs, ys, s=[area(p["shifts"]) for p in sweep], facecolor="white",
                edgecolor="black", zorder=2, label="Baseline, q_c swept",
            )  # fmt: skip
            handles.setdefault("sweep", h)
            for p in sweep:
                if p["shift_cost_gps"] == ref_q:
                    continue  # the filled baseline point; the legend names its q_c
                ax.annotate(
                    f"{p['shift_cost_gps']:g}", (p["accel_rmse"], p["mpg_pct_vs_baseline"]),
                    textcoords="offset points", xytext=(8, 6), fontsize=7, color="dimgray",
                )  # fmt: skip
        for key, r in rows.items():
            label = _label(key) + (f" (q_c {ref_q:g})" if key == "baseline" else "")
            h = ax.scatter(
                [r["accel_rmse"]], [r["mpg_pct_vs_baseline"]], s=[area(r["shifts"])],
                color=_COLOURS.get(key, "tab:red"), marker="s" if key == "dp" else "o",
                edgecolor="black", linewidth=0.5, zorder=4, label=label,
            )  # fmt: skip
            handles.setdefault(key, h)
        for fam, info in doc["seeds"].items():
            entry = info["cycles"].get(cycle)
            if not entry:
                continue
            g = entry["spread"]["mpg_pct_vs_baseline"]
            e = entry["spread"]["accel_rmse"]
            n = entry["spread"]["shifts"]
            colour = _COLOURS.get(fam, "tab:red")
            ax.errorbar(
                [e["mean"]], [g["mean"]],
                xerr=[[e["mean"] - e["min"]], [e["max"] - e["mean"]]],
                yerr=[[g["mean"] - g["min"]], [g["max"] - g["mean"]]],
                fmt="none", ecolor=colour, elinewidth=1.2, capsize=4, zorder=3,
            )  # fmt: skip
            h = ax.scatter(
                [e["mean"]], [g["mean"]], s=[area(n["mean"])], marker="D", facecolor="white",
                edgecolor=colour, linewidth=1.5, zorder=3,
                label=f"{_label(fam)} seeds: mean, min/max bars (n={g['n']})",
            )  # fmt: skip
            handles.setdefault(f"seeds:{fam}", h)
        ax.axhline(0.0, color="lightgray", lw=0.8, zorder=0)
        ax.set_ylabel("MPG gain vs baseline [%]")
        _pareto_yscale(ax, rows, sweep, doc["seeds"], cycle)
        ceil = doc["ceilings"][cycle]["gain_pct"]
        ax.set_title(f"{cycle}: same-motion ceiling {_pct(ceil)}", fontsize=10)
        ax.set_xlabel("accel RMSE [m/s²]")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(cycles) :]:
        ax.set_visible(False)
    sizes = sorted({_one_digit(top * f) for f in (0.25, 0.5, 1.0)})
    from matplotlib.lines import Line2D

    size_handles = [
        Line2D(
            [],
            [],
            ls="none",
            marker="o",
            markersize=math.sqrt(area(v)),
            markerfacecolor="lightgray",
            markeredgecolor="black",
            label=f"{v} shifts",
        )
        for v in sizes
        if v > 0
    ]
    fig.legend(
        handles=list(handles.values()) + size_handles,
        loc="center right",
        fontsize=8,
        frameon=False,
        labelspacing=1.2,
        borderpad=1.0,
    )
    fig.suptitle("MPG gain against acceleration tracking (marker area: shifts)")
    fig.tight_layout(rect=(0, 0, 1 - legend_w / fig_w, 1))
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
    p.add_argument(
        "--policy-a-plus",
        type=Path,
        default=None,
        help="RL A+ policy file (richer observation; default policies/rl_a_plus.onnx if it exists)",
    )
    p.add_argument(
        "--seeds-a",
        type=Path,
        nargs="+",
        default=None,
        metavar="P.onnx",
        help=f"RL A seed policy files for the seed spread (default: {SEED_FAMILIES['rl_a']})",
    )
    p.add_argument(
        "--seeds-b",
        type=Path,
        nargs="+",
        default=None,
        metavar="P.onnx",
        help=f"RL B seed policy files for the seed spread (default: {SEED_FAMILIES['rl_b']})",
    )
    p.add_argument(
        "--shift-costs",
        type=float,
        nargs="*",
        default=None,
        metavar="Q",
        help="the baseline's shift costs q_c to sweep, g/s (default: "
        f"{' '.join(f'{q:g}' for q in DEFAULT_SHIFT_COSTS_GPS)}; none given: no sweep)",
    )
    p.add_argument("--no-dp", action="store_true", help="leave out the DP-oracle row")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _default_seeds(pattern: str) -> list[Path]:
    """Seed files matching ``pattern`` (``policies/seeds/…``) in the working directory, else in
    the shipped policy directory's ``seeds/`` (the rule of ``resolve_policy_path``: a path that
    exists is used as given, otherwise the shipped one)."""
    from controller.policy import shipped_policy_dir

    here = sorted(Path().glob(pattern))
    if here:
        return here
    return sorted(shipped_policy_dir().glob(pattern.removeprefix("policies/")))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift report``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from controller.policy import (
        PolicyError,
        check_policy_file,
        resolve_policy_path,
        shipped_policy_dir,
    )
    from plant_sim.cycles import CycleError, load_cycle

    try:
        for c in args.cycle or DEFAULT_CYCLES:  # every input is checked before any run
            load_cycle(c)
    except CycleError as exc:
        print(f"ecoshift report: error: {exc}", file=sys.stderr)
        return 2
    policies: dict[str, Path] = {}
    notes: list[str] = []  # printed once every input has passed, so a failure is one line
    for key, given in (("rl_a", args.policy_a), ("rl_b", args.policy_b)):
        # the shipped files are found wherever the command runs (one rule with demo/evaluate)
        path = resolve_policy_path(given if given is not None else f"{key}.onnx")
        if given is None and not path.is_file():
            notes.append(f"no shipped {key}.onnx, leaving out {_label(key)}")
            continue
        try:
            policies[key] = check_policy_file(path)  # refused before anything runs
        except PolicyError as exc:
            print(f"ecoshift report: error: {exc}", file=sys.stderr)
            return 2
    plus = args.policy_a_plus
    if plus is None and (shipped_policy_dir() / "rl_a_plus.onnx").is_file():
        plus = shipped_policy_dir() / "rl_a_plus.onnx"  # optional: no note when absent
    seeds: dict[str, list[Path]] = {}
    for fam, given in (("rl_a", args.seeds_a), ("rl_b", args.seeds_b)):
        found = list(given) if given is not None else _default_seeds(SEED_FAMILIES[fam])
        if found:
            seeds[fam] = found
        else:
            notes.append(f"no {SEED_FAMILIES[fam]}, no seed spread for {_label(fam)}")
    costs = DEFAULT_SHIFT_COSTS_GPS if args.shift_costs is None else tuple(args.shift_costs)
    try:
        if plus is not None:
            policies["rl_a_plus"] = check_policy_file(plus)
        for fam, paths in seeds.items():
            for p in paths:
                try:
                    check_policy_file(p)
                except PolicyError as exc:
                    raise PolicyError(f"{_label(fam)} seed policy: {exc}") from exc
        for q in costs:
            if not (math.isfinite(q) and q >= 0):
                raise ValueError(f"--shift-costs: q_c must be a finite number >= 0 g/s, got {q!r}")
    except (PolicyError, ValueError) as exc:
        print(f"ecoshift report: error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        print(f"ecoshift report: note: {note}", file=sys.stderr)
    try:
        doc = build_report(
            args.out,
            args.cycle or DEFAULT_CYCLES,
            policies,
            include_dp=not args.no_dp,
            seeds=seeds,
            shift_costs_gps=costs,
            command=shlex.join(["ecoshift", "report", *argv]),
            progress=not args.no_progress,
        )
    except (CycleError, PolicyError, ValueError) as exc:
        print(f"ecoshift report: error: {exc}", file=sys.stderr)
        return 2
    for cycle, rs in doc["cycles"].items():
        ceil = doc["ceilings"][cycle]
        print(f"{cycle:<16} same-motion ceiling MPG {ceil['mpg']:.3f} ({_pct(ceil['gain_pct'])})")
        for key, r in rs.items():
            pct = (
                ""
                if key == "baseline"
                else f" ({r['mpg_pct_vs_baseline']:+.2f} %, {_share(r['headroom_share_pct'])} "
                "of the headroom)"
            )
            print(
                f"{cycle:<16} {_label(key):<20} MPG {r['mpg']:.3f}{pct}  RMSE "
                f"{r['accel_rmse']:.3f}  shifts {r['shifts']}  collisions {r['collisions']}"
            )
        for fam, info in doc["seeds"].items():
            entry = info["cycles"].get(cycle)
            if entry:
                g = entry["spread"]["mpg_pct_vs_baseline"]
                print(
                    f"{cycle:<16} {_label(fam) + ' seeds':<20} gain mean {_pct(g['mean'])}, min "
                    f"{_pct(g['min'])}, max {_pct(g['max'])} (n={g['n']})"
                )
    print(
        f"wrote {Path(args.out) / 'table2.md'} and table2.json, pareto.png, traces_*.png, "
        "bsfc_*.png"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
