"""Learner updates per second for the presets, with the batch layout, on synthetic windows.

    python bench/learner_bench.py [--presets cpu paper] [--updates 5] [--threads 2] [--json OUT]

Each preset gets a learner and a replay filled with synthetic trajectories (random states and
actions, episodes ending terminal or truncated; no simulator), one warm-up update, then
``--updates`` timed updates of ``Learner.update(replay.sample(...))``. The anchor, measured in
the same run on the same rows, is one flat, unchunked pass of the target critic over the
E-step grid (S states x M samples x 3 gears) - the naive way to write the dominant cost - and
the bench prints the whole update's time as a ratio of it. It also prints the learner wall time
implied by the preset's ``max_learner_updates``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np
import torch

from training.config import get_preset
from training.learner import Learner
from training.replay import SequenceReplay, Transitions

OBS_MEAN = np.array([10.0, 0.0, 0.0, 5.5])
OBS_STD = np.array([8.0, 1.0, 1.0, 3.0])


def synthetic_replay(window: int, streams: int = 16, steps: int = 600, seed: int = 0):
    """Random trajectories with the replay's invariants (episode ends every ~200 steps)."""
    rng = np.random.default_rng(seed)
    rep = SequenceReplay(streams, streams * steps, window, seed=seed)
    for s in range(streams):
        obs = np.stack(
            [
                rng.uniform(0, 30, steps + 1),
                rng.normal(0, 1, steps + 1),
                rng.normal(0, 1, steps + 1),
                rng.integers(1, 11, steps + 1),
            ],
            axis=1,
        ).astype(np.float32)
        mask = np.ones((steps + 1, 3), dtype=np.float32)
        mask[obs[:, 3] == 1, 0] = 0
        mask[obs[:, 3] == 10, 2] = 0
        ends = np.zeros(steps, dtype=bool)
        ends[199::200] = True
        rep.add_trajectory(
            s,
            Transitions(
                obs=obs[:-1],
                gear_mask=mask[:-1],
                torque_norm=rng.normal(0, 0.5, steps).astype(np.float32),
                gear_cmd=np.ones(steps, dtype=np.int64),
                reward=-rng.random(steps).astype(np.float32),
                terminal=ends & (rng.random(steps) < 0.5),
                truncated=ends,
                log_mu_c=np.full(steps, -0.5, np.float32),
                log_mu_d=np.full(steps, -1.1, np.float32),
                next_obs=obs[1:],
                next_gear_mask=mask[1:],
            ),
        )
    return rep


def bench_preset(name: str, updates: int) -> dict:
    preset = get_preset(name)
    cfg = preset.learner
    rep = synthetic_replay(cfg.retrace_steps)
    learner = Learner(cfg, OBS_MEAN, OBS_STD, seed=0)
    learner.update(rep.sample(cfg.sequences_per_batch))  # warm-up
    times = []
    for _ in range(updates):
        batch = rep.sample(cfg.sequences_per_batch)
        t0 = time.perf_counter()
        learner.update(batch)
        times.append(time.perf_counter() - t0)

    # Anchor: naive flat target-critic pass over the same E-step grid.
    s, m = cfg.states_per_batch, cfg.num_action_samples
    critic = learner.target_critic
    obs = torch.from_numpy(rep.sample(cfg.sequences_per_batch).obs.reshape(s, 4))
    u = torch.randn(s, m)
    anchor = []
    with torch.no_grad():
        for _ in range(max(2, updates // 2)):
            t0 = time.perf_counter()
            o = obs[:, None, None, :].expand(s, m, 3, 4).reshape(-1, 4)
            uu = u[:, :, None].expand(s, m, 3).reshape(-1)
            g = torch.arange(3).repeat(s * m)
            critic(o, uu, g)
            anchor.append(time.perf_counter() - t0)

    t_update = statistics.median(times)
    t_anchor = statistics.median(anchor)
    return {
        "preset": name,
        "layout": cfg.batch_layout(),
        "states_per_batch": cfg.states_per_batch,
        "updates_timed": updates,
        "s_per_update_median": t_update,
        "updates_per_s": 1.0 / t_update,
        "anchor_flat_critic_grid_s": t_anchor,
        "ratio_update_over_anchor": t_update / t_anchor,
        "max_learner_updates": preset.max_learner_updates,
        "implied_learner_wall_time_h": preset.max_learner_updates * t_update / 3600.0,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--updates", type=int, default=5, help="timed updates per preset")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--json", help="write results as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    machine = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
    }
    print(f"torch {machine['torch']}, {machine['threads']} threads, {machine['cpus']} CPUs")
    results = []
    for name in args.presets:
        r = bench_preset(name, args.updates)
        results.append(r)
        print(f"\n[{name}] {r['layout']}")
        print(
            f"  update: {r['s_per_update_median'] * 1e3:8.1f} ms median over "
            f"{r['updates_timed']}  ->  {r['updates_per_s']:.2f} updates/s"
        )
        print(
            f"  anchor (flat target-critic pass over the E-step grid): "
            f"{r['anchor_flat_critic_grid_s'] * 1e3:.1f} ms; update / anchor = "
            f"{r['ratio_update_over_anchor']:.2f}"
        )
        print(
            f"  {r['max_learner_updates']} updates (preset budget) ~ "
            f"{r['implied_learner_wall_time_h']:.2f} h of learner time"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"machine": machine, "results": results}, fh, indent=2)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
