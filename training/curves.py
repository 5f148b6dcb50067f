"""Learning-curve log: one CSV row per training cycle, and a PNG of the curves.

The CSV is the record ``bench/train_bench.py`` reads (time to +10 % MPG) and the source of the
PNG, so its columns are fixed here (:data:`CSV_COLUMNS`) and checked on resume.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

__all__ = [
    "CSV_COLUMNS",
    "append_row",
    "plot_curves",
    "plot_seed_curves",
    "read_rows",
    "truncate_rows",
]

CSV_COLUMNS: tuple[str, ...] = (
    "cycle",
    "env_steps",
    "learner_updates",
    "wall_time_s",
    "train_reward_mean",
    "train_episodes",
    "train_mpg",
    "train_collisions",
    "eval_reward_mean",
    "eval_mpg",
    "eval_mpg_gain_pct",
    "eval_accel_rmse",
    "eval_shifts",
    "eval_collisions",
    "eval_min_gap_m",
    "eval_score",
    "is_best",
    "critic_loss",
    "q_mean",
    "eta",
    "alpha_mean",
    "alpha_gear",
    "kl_mean_rel",
    "kl_gear_rel",
    "kl_q_rel",
    "policy_std_mean",
    "gear_entropy",
    "retrace_c_mean",
)
"""Columns of ``curves.csv``. cycle 0 is the warm-started policy before any RL update."""


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)


def append_row(path: Path, row: dict[str, Any]) -> None:
    """Append one row (all :data:`CSV_COLUMNS`, no others); writes the header for a new file."""
    missing = [c for c in CSV_COLUMNS if c not in row]
    extra = [c for c in row if c not in CSV_COLUMNS]
    if missing or extra:
        raise ValueError(f"{path}: row missing {missing} / unknown {extra}")
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        if new:
            w.writerow(CSV_COLUMNS)
        w.writerow([_fmt(row[c]) for c in CSV_COLUMNS])


def read_rows(path: Path) -> list[dict[str, float]]:
    """All rows as floats (empty cells -> nan). A wrong header is an error naming the file."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return []
        if tuple(header) != CSV_COLUMNS:
            raise ValueError(f"{path}: header {header} is not the ecoshift curves header")
        rows = []
        for lineno, rec in enumerate(reader, start=2):
            if len(rec) != len(CSV_COLUMNS):
                raise ValueError(f"{path}:{lineno}: {len(rec)} fields, expected {len(CSV_COLUMNS)}")
            rows.append({c: (float(v) if v != "" else math.nan) for c, v in zip(CSV_COLUMNS, rec)})
    return rows


def truncate_rows(path: Path, last_cycle: int) -> int:
    """Drop rows with cycle > last_cycle (a crash between log and checkpoint); returns kept."""
    if not path.exists():
        return 0
    rows = read_rows(path)
    keep = [r for r in rows if r["cycle"] <= last_cycle]
    if len(keep) != len(rows):
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
        with open(path, "w", encoding="utf-8") as f:
            f.write("\n".join(lines[: 1 + len(keep)]) + "\n")
    return len(keep)


def plot_curves(csv_path: Path, png_path: Path, title: str = "") -> None:
    """Four panels against training cycles (probes between them): MPG gain, accel RMSE, shifts,
    reward per step (eval, and the exploring training reward per cycle); the best score starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(csv_path)
    if not rows:
        return
    x = [r["cycle"] for r in rows]
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True)
    panels = (
        ("eval_mpg_gain_pct", "eval MPG vs baseline [%]", 10.0),
        ("eval_accel_rmse", "eval accel RMSE [m/s²]", 0.40),
        ("eval_shifts", "eval shifts [-]", None),
        ("eval_reward_mean", "reward per step [-]", None),
    )
    marked = [r for r in rows if r["is_best"] == 1.0]
    best = marked[-1] if marked else None  # the trainer marks each new best: the last one holds
    for ax, (col, label, limit) in zip(axes.flat, panels):
        ax.plot(x, [r[col] for r in rows], marker="o", ms=3, label="eval")
        if best is not None:
            ax.plot([best["cycle"]], [best[col]], "r*", ms=11, label="best score")
        if limit is not None:
            ax.axhline(limit, color="gray", ls="--", lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    trained = [r for r in rows if math.isfinite(r["train_reward_mean"])]
    axes[1, 1].plot(
        [r["cycle"] for r in trained],
        [r["train_reward_mean"] for r in trained],
        "s",
        ms=5,
        label="train (exploring, per cycle)",
    )
    axes[1, 1].legend(fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("training cycle (0 = warm start)")
    fig.suptitle(title or csv_path.parent.name)
    # fixed margins, not tight_layout: the trainer redraws this after every evaluation and
    # tight_layout's text measuring was a third of each redraw (0.55 -> 0.37 s)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.92, bottom=0.08, hspace=0.12, wspace=0.25)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


def plot_seed_curves(
    runs: dict[str, Path], png_path: Path, title: str = "", baseline_shifts: float | None = None
) -> dict[str, dict[str, float]]:
    """Overlay the evaluation curves of several runs (one line per run, e.g. per seed).

    Panels over learner updates: MPG gain (%), accel RMSE, shifts and the eval reward per step.
    Returns each run's final and best row (gain, RMSE, shifts) for the spread table in the
    docs. A run without ``curves.csv`` is an error naming it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("eval_mpg_gain_pct", "MPG vs baseline (%)"),
        ("eval_accel_rmse", "accel RMSE (m/s²)"),
        ("eval_shifts", "shifts"),
        ("eval_reward_mean", "eval reward per step"),
    )
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    summary: dict[str, dict[str, float]] = {}
    for label, run_dir in runs.items():
        csv_path = Path(run_dir) / "curves.csv"
        if not csv_path.is_file():
            raise FileNotFoundError(f"{csv_path}: no such file (run {label!r})")
        rows = read_rows(csv_path)
        x = [r["learner_updates"] for r in rows]
        for ax, (col, name) in zip(axes, panels):
            ax.plot(x, [r[col] for r in rows], marker=".", label=label)
            best = [r for r in rows if r["is_best"]]
            if best:
                ax.plot(best[-1]["learner_updates"], best[-1][col], "k*", ms=10)
            ax.set_xlabel("learner updates")
            ax.set_title(name, fontsize=10)
        last = rows[-1]
        pick = next((r for r in reversed(rows) if r["is_best"]), last)
        summary[label] = {
            "final_updates": last["learner_updates"],
            "final_gain_pct": last["eval_mpg_gain_pct"],
            "final_rmse": last["eval_accel_rmse"],
            "final_shifts": last["eval_shifts"],
            "best_updates": pick["learner_updates"],
            "best_gain_pct": pick["eval_mpg_gain_pct"],
            "best_rmse": pick["eval_accel_rmse"],
            "best_shifts": pick["eval_shifts"],
        }
    axes[0].axhline(0.0, color="grey", lw=0.8)
    if baseline_shifts is not None:
        axes[2].axhline(baseline_shifts, color="grey", lw=0.8, ls="--")
    axes[0].legend(fontsize=8)
    fig.suptitle(title + "  (★ = the run's pick)", fontsize=11)
    fig.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return summary
