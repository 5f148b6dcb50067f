"""The sweep's results: one row per trial (Markdown + CSV) and the Pareto figure.

A trial's row is its best evaluation (the ``is_best`` row of its ``curves.csv``, the policy in
``best.pt``; the last row when no evaluation was admissible). The figure puts every
evaluation of every trial at (acceleration RMSE, MPG gain over the baseline): fuel against
drivability, the trade-off Table 2 reports; the trials' best points that no other best point
beats on both axes are the Pareto front.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from training.curves import read_rows

METRICS = (
    "cycle",
    "eval_mpg",
    "eval_mpg_gain_pct",
    "eval_accel_rmse",
    "eval_shifts",
    "eval_collisions",
    "eval_score",
    "wall_time_s",
)
"""Columns taken from the trial's best ``curves.csv`` row (``cycle`` becomes ``best_cycle``)."""


def best_row(rows: list[dict[str, float]]) -> dict[str, float] | None:
    """The last row marked best, else the last row, else None."""
    best = [r for r in rows if r.get("is_best") == 1]
    if best:
        return best[-1]
    return rows[-1] if rows else None


def trial_rows(trials: list[dict[str, Any]], results: dict[str, dict], out: Path) -> list[dict]:
    """Table rows: the trial's flags, its status and its best evaluation."""
    flag_keys = sorted({k for t in trials for k in t["flags"]})
    rows = []
    for t in trials:
        res = results.get(t["name"], {"status": "not run"})
        row: dict[str, Any] = {"trial": t["name"], "status": res.get("status", "not run")}
        row.update({k: t["flags"].get(k, "") for k in flag_keys})
        curves = out / "trials" / t["name"] / "curves.csv"
        best = best_row(read_rows(curves)) if curves.is_file() else None
        for key in METRICS:
            col = "best_cycle" if key == "cycle" else key
            row[col] = "" if best is None else best.get(key, "")
        row["attempts"] = res.get("attempts", 0)
        row["error"] = res.get("error", "")
        rows.append(row)
    return rows


def _cell(v: Any) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return f"{v:.4g}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def write_tables(rows: list[dict], out: Path) -> tuple[Path, Path]:
    """``OUT/results.csv`` and ``OUT/results.md``."""
    csv_path, md_path = out / "results.csv", out / "results.md"
    cols = list(rows[0]) if rows else ["trial", "status"]
    with open(csv_path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: _cell(v) if isinstance(v, float) else v for k, v in r.items()})
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_cell(r[c])[:200] for c in cols) + " |" for r in rows]
    ok = sum(1 for r in rows if r["status"] == "ok")
    head = [
        "# Sweep results",
        "",
        f"{len(rows)} trials, {ok} finished, {len(rows) - ok} not. Each row: the trial's best "
        "evaluation (curves.csv `is_best`); MPG gain is over the baseline on the evaluation "
        "cycle; score = gain when RMSE <= the bound and no collision.",
        "",
        "![pareto](pareto.png)",
        "",
    ]
    md_path.write_text("\n".join(head + lines) + "\n", encoding="utf-8")
    return csv_path, md_path


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points (rmse, gain) no other point dominates (lower RMSE, higher gain)."""
    front = []
    for i, (r, g) in enumerate(points):
        if not (math.isfinite(r) and math.isfinite(g)):
            continue
        dominated = any(
            (r2 <= r and g2 >= g) and (r2 < r or g2 > g)
            for j, (r2, g2) in enumerate(points)
            if j != i and math.isfinite(r2) and math.isfinite(g2)
        )
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])


def plot_pareto(rows: list[dict], out: Path, rmse_max: float | None = 0.40) -> Path:
    """``OUT/pareto.png``: every evaluation of every trial, best points, and their front."""
    from training.report import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    best_pts: list[tuple[float, float]] = []
    labels: list[str] = []
    for r in rows:
        curves = out / "trials" / r["trial"] / "curves.csv"
        if curves.is_file():
            evals = read_rows(curves)
            xs = [e["eval_accel_rmse"] for e in evals]
            ys = [e["eval_mpg_gain_pct"] for e in evals]
            ax.scatter(xs, ys, s=10, color="0.75", zorder=1)
        x, y = r.get("eval_accel_rmse"), r.get("eval_mpg_gain_pct")
        if isinstance(x, float) and isinstance(y, float) and math.isfinite(x + y):
            best_pts.append((x, y))
            labels.append(r["trial"])
    front = pareto_front(best_pts)
    if best_pts:
        ax.scatter(*zip(*best_pts), s=30, color="tab:blue", zorder=2, label="trial best")
    if front:
        fx, fy = zip(*(best_pts[i] for i in front))
        ax.plot(fx, fy, "-o", color="tab:red", zorder=3, label="Pareto front")
        for i in front:
            ax.annotate(labels[i][:30], best_pts[i], fontsize=7, xytext=(4, 4),
                        textcoords="offset points")  # fmt: skip
    if rmse_max is not None:
        ax.axvline(rmse_max, color="0.4", ls="--", lw=1, label=f"RMSE bound {rmse_max}")
    ax.axhline(0.0, color="0.4", lw=0.8)
    ax.set_xlabel("acceleration RMSE on the evaluation cycle (m/s²)")
    ax.set_ylabel("MPG gain over the baseline (%)")
    ax.set_title(f"sweep: {len(rows)} trials (grey: every evaluation)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = out / "pareto.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
