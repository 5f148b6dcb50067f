"""Seed spread of training runs: their evaluation curves overlaid (one PNG) and a table.

    python bench/seed_spread.py --runs runs/rl_a runs/rl_a_seed2 runs/rl_a_seed3 \
        --png docs/img/rl_a_seeds.png

Reads each run's ``curves.csv`` (probes and cycle ends on the run's evaluation cycle, a training
cycle) and prints, per run, the final evaluation and the run's pick, then the spread (max - min)
of the final and picked gains: issue 11's "3 seeds within 0.5 pp" criterion.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.curves import plot_seed_curves


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", type=Path, required=True, help="run directories")
    p.add_argument("--png", type=Path, required=True, help="output PNG")
    p.add_argument("--title", default="", help="figure title")
    p.add_argument("--baseline-shifts", type=float, default=None, help="dashed line in shifts")
    args = p.parse_args()
    try:
        summary = plot_seed_curves(
            {r.name: r for r in args.runs}, args.png, args.title, args.baseline_shifts
        )
    except FileNotFoundError as exc:
        print(f"seed_spread: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.png}")
    print(
        "| run | final update | final gain | final RMSE | final shifts | pick update | pick gain |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, s in summary.items():
        print(
            f"| {name} | {s['final_updates']:.0f} | {s['final_gain_pct']:+.2f} % | "
            f"{s['final_rmse']:.3f} | {s['final_shifts']:.0f} | {s['best_updates']:.0f} | "
            f"{s['best_gain_pct']:+.2f} % |"
        )
    for key in ("final_gain_pct", "best_gain_pct"):
        vals = [s[key] for s in summary.values()]
        print(
            f"spread of {key}: {max(vals) - min(vals):.2f} pp (min {min(vals):+.2f}, "
            f"max {max(vals):+.2f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
