"""Shared helpers of the training-loop and report tests: a short cycle CSV and tiny-run flags."""

from __future__ import annotations

from pathlib import Path

from plant_sim.cycles import load_cycle


def write_slice(path: Path, seconds: float = 60.0) -> Path:
    """The first ``seconds`` of ftp_hudds (standstill, launch, a speed wave) as a cycle CSV."""
    cyc = load_cycle("ftp_hudds")
    keep = cyc.time_s <= seconds
    rows = "\n".join(f"{t:.1f},{v:.6f}" for t, v in zip(cyc.time_s[keep], cyc.speed_mps[keep]))
    path.write_text("time_s,speed_mps\n" + rows + "\n", encoding="utf-8")
    return path


def tiny_args(cycle_csv: Path, out: Path, cycles: int, *extra: str) -> list[str]:
    """A run of seconds: the smoke preset's tiny networks (32x32, the same code paths as the
    cpu preset's 256-wide ones at a quarter of the cost), the cpu preset's 1 s gear decisions,
    4 trucks, an update every 40 steps."""
    return [
        "--preset", "smoke", "--reward", "A", "--seed", "3", "--out", str(out),
        "--cycles", str(cycles), "--cycle", str(cycle_csv), "--num-envs", "4",
        "--env-steps-per-update", "40", "--critic-warmup-updates", "5", "--bc-steps", "30",
        "--gear-decision-steps", "10", "--threads", "1", "--no-progress", *extra,
    ]  # fmt: skip
