"""Training throughput: env steps/s, learner updates/s, and the wall time to reach the RL A target.

    python bench/train_bench.py [--runs runs/rl_a runs/rl_b] [--num-envs 8] [--steps 2000]
                                [--updates 20] [--threads 1] [--preset cpu]

Measured in this run, on this machine:

* **env steps/s** of the training loop's acting path — ``Learner.act(deterministic=False)`` for
  ``--num-envs`` trucks, ``VecPlantEnv.step`` on ``ftp_hudds`` with lead randomisation, and
  ``SequenceReplay.add`` — in steps of the whole batch and in vehicle-steps. The anchor is the
  bare simulator stepped with the baseline's actions on the same env (no torch, no replay), and
  the bench prints acting-path / anchor.
* **learner updates/s** of the preset on windows sampled from a replay filled with real
  baseline-driven transitions (the warm start of ``ecoshift train``), with ``--threads``
  torch threads, and the implied time per ftp_hudds training cycle at the loop's
  ``env_steps_per_update``.
* **time to target** for each run directory given with ``--runs``: the wall time of the first
  ``curves.csv`` row (ftp_hudds evaluations) that meets issue 11's RL A target — MPG gain >= the
  DP oracle's +1.03 %, accel RMSE <= the baseline's 0.227, shifts <= the baseline's 445, no
  collision (``--target-pct/--rmse-max/--shifts-max``) — or, if none did, the best admissible
  gain and when it was reached.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from controller.baseline import BaselineController
from plant_sim.env import VecPlantEnv
from training.config import get_preset
from training.curves import read_rows
from training.learner import Learner
from training.networks import obs_stats_from_samples
from training.replay import SequenceReplay, Transitions
from training.train import LOOP_PRESETS
from training.warmstart import collect_baseline, next_state


def bench_env(num_envs: int, steps: int, learner: Learner, replay: SequenceReplay) -> None:
    env = VecPlantEnv(num_envs, "ftp_hudds", reward="A", randomize_lead=True, seed=5)
    scale = env.wheel_torque_max_nm
    base = BaselineController(spec=env.params.vehicle)
    base.reset(num_envs)
    obs, info = env.reset(seed=5)
    env.step((np.zeros(num_envs), np.zeros(num_envs, np.int64)))  # compile / warm
    obs, info = env.reset(seed=5)
    t0 = time.perf_counter()
    for _ in range(steps):
        torque, gear = base.act(obs, info["gear_mask"], env.signals())
        obs, _r, _te, _tr, info = env.step((torque, gear))
    anchor = (time.perf_counter() - t0) / steps

    obs, info = env.reset(seed=6)
    mask = info["gear_mask"]
    t0 = time.perf_counter()
    for _ in range(steps):
        act = learner.act(obs, mask, deterministic=False)
        obs2, reward, term, trunc, info2 = env.step(
            (np.clip(act.torque_norm, -1, 1).astype(np.float64) * scale, act.gear_cmd - 1)
        )
        nobs, nmask = next_state(obs2, info2["gear_mask"], term | trunc, info2)
        replay.add(
            Transitions(
                obs=obs.astype(np.float32),
                gear_mask=mask.astype(np.float32),
                torque_norm=act.torque_norm,
                gear_cmd=act.gear_cmd,
                reward=reward.astype(np.float32),
                terminal=term,
                truncated=trunc,
                log_mu_c=act.log_mu_c,
                log_mu_d=act.log_mu_d,
                next_obs=nobs,
                next_gear_mask=nmask,
            )
        )
        obs, mask = obs2, info2["gear_mask"]
    acting = (time.perf_counter() - t0) / steps
    print(f"[env] {num_envs} trucks on ftp_hudds, {steps} steps")
    print(
        f"  acting path (act + step + replay.add): {1 / acting:8.0f} steps/s "
        f"= {num_envs / acting:9.0f} vehicle-steps/s ({acting * 1e3:.3f} ms/step)"
    )
    print(
        f"  anchor (baseline + bare env.step):     {1 / anchor:8.0f} steps/s "
        f"= {num_envs / anchor:9.0f} vehicle-steps/s; acting / anchor = {acting / anchor:.2f}"
    )


def bench_updates(learner: Learner, replay: SequenceReplay, updates: int, preset: str) -> None:
    cfg = learner.config
    learner.update(replay.sample(cfg.sequences_per_batch))  # warm-up
    times = []
    for _ in range(updates):
        t0 = time.perf_counter()
        learner.update(replay.sample(cfg.sequences_per_batch))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    loop = LOOP_PRESETS.get(preset)
    print(f"[learner] preset {preset}: {cfg.batch_layout()}, {torch.get_num_threads()} thread(s)")
    print(f"  update: {med * 1e3:.1f} ms median over {updates} -> {1 / med:.2f} updates/s")
    if loop is not None:
        per_cycle = 29_350 // loop.env_steps_per_update  # one pass of ftp_hudds
        print(
            f"  one ftp_hudds training cycle = {per_cycle} updates (1 per "
            f"{loop.env_steps_per_update} env steps) ~ {per_cycle * med / 60:.1f} min "
            "of learner time"
        )


def time_to_target(
    run_dir: Path, target_pct: float = 1.03, rmse_max: float = 0.227, shifts_max: int = 445
) -> None:
    csv = run_dir / "curves.csv"
    if not csv.is_file():
        print(f"[time to +{target_pct:.2f} %] {run_dir}: no curves.csv")
        return
    rows = read_rows(csv)
    ok = [
        r
        for r in rows
        if r["eval_accel_rmse"] <= rmse_max
        and r["eval_collisions"] == 0
        and r["eval_shifts"] <= shifts_max
    ]
    hit = [r for r in ok if r["eval_mpg_gain_pct"] >= target_pct]
    if hit:
        r = hit[0]
        print(
            f"[time to +{target_pct:.2f} %] {run_dir}: reached at cycle {r['cycle']:.2f}, "
            f"{r['wall_time_s'] / 60:.1f} min, {r['learner_updates']:.0f} updates "
            f"({r['eval_mpg_gain_pct']:+.2f} %, RMSE {r['eval_accel_rmse']:.3f})"
        )
        return
    best = max(ok, key=lambda r: r["eval_mpg_gain_pct"], default=None)
    last = rows[-1] if rows else None
    if best is None or last is None:
        print(f"[time to +{target_pct:.2f} %] {run_dir}: no admissible evaluation")
        return
    print(
        f"[time to +{target_pct:.2f} %] {run_dir}: NOT reached in {last['wall_time_s'] / 60:.1f} "
        f"min / {last['cycle']:.2f} cycles; best admissible {best['eval_mpg_gain_pct']:+.2f} % at "
        f"cycle {best['cycle']:.2f} ({best['wall_time_s'] / 60:.1f} min)"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="*", type=Path, default=[Path("runs/rl_a"), Path("runs/rl_b")])
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--target-pct", type=float, default=1.03, help="MPG gain target (DP oracle)")
    p.add_argument("--rmse-max", type=float, default=0.227, help="accel RMSE bound (baseline's)")
    p.add_argument("--shifts-max", type=int, default=445, help="shift bound (baseline's)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    preset = get_preset(args.preset)
    cfg = preset.learner
    env = VecPlantEnv(args.num_envs, "ftp_hudds", reward="A", randomize_lead=True, seed=4)
    replay = SequenceReplay(
        args.num_envs, preset.replay.capacity_transitions, cfg.retrace_steps, seed=4
    )
    data = collect_baseline(env, 3000, env.wheel_torque_max_nm, replay=replay, seed=4)
    mean, std = obs_stats_from_samples(data.obs)
    learner = Learner(cfg, mean, std, seed=4, num_threads=args.threads)
    bench_env(args.num_envs, args.steps, learner, replay)
    bench_updates(learner, replay, args.updates, args.preset)
    for run in args.runs:
        time_to_target(run, args.target_pct, args.rmse_max, args.shifts_max)
    if not math.isfinite(data.reward_mean):
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
