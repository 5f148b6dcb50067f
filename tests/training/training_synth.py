"""Synthetic data for the training tests: synthetic trajectories with known episode structure.

The trajectories are not physics: they only need the replay's invariants (contiguous
episodes, next_obs == following obs inside an episode, gear masks consistent with the gear
number) and enough variety for the networks to see different inputs.
"""

from __future__ import annotations

import numpy as np

from training.replay import SequenceReplay, Transitions

OBS_MEAN = np.array([10.0, 0.0, 0.0, 5.5])
OBS_STD = np.array([8.0, 1.0, 1.0, 3.0])


def gear_mask_for(gear: np.ndarray, num_gears: int = 10) -> np.ndarray:
    """Down forbidden in first gear, up forbidden in top gear, hold always allowed."""
    mask = np.ones((gear.shape[0], 3), dtype=np.float32)
    mask[gear <= 1, 0] = 0.0
    mask[gear >= num_gears, 2] = 0.0
    return mask


def make_episode(
    rng: np.random.Generator, steps: int, end: str, episode_id: int = 0
) -> Transitions:
    """One episode of ``steps`` transitions ending "terminal", "truncated" or "open".

    ``obs[:, 0]`` encodes ``1000 * episode_id + t`` so a test can tell which episode and step a
    state came from; the final next_obs carries t = steps.
    """
    t = np.arange(steps + 1)
    gear = rng.integers(1, 11, size=steps + 1).astype(np.float32)
    obs = np.stack(
        [
            1000.0 * episode_id + t,
            rng.normal(0.0, 1.0, steps + 1),
            rng.normal(0.0, 1.0, steps + 1),
            gear,
        ],
        axis=1,
    ).astype(np.float32)
    mask = gear_mask_for(gear)
    gear_cmd = np.array([rng.choice(np.flatnonzero(m)) for m in mask[:-1]], dtype=np.int64)
    terminal = np.zeros(steps, dtype=bool)
    truncated = np.zeros(steps, dtype=bool)
    if end == "terminal":
        terminal[-1] = True
    elif end == "truncated":
        truncated[-1] = True
    elif end != "open":
        raise ValueError(end)
    return Transitions(
        obs=obs[:-1],
        gear_mask=mask[:-1],
        torque_norm=rng.normal(0.0, 0.5, steps).astype(np.float32),
        gear_cmd=gear_cmd,
        reward=-rng.random(steps).astype(np.float32),
        terminal=terminal,
        truncated=truncated,
        log_mu_c=rng.normal(-0.5, 0.3, steps).astype(np.float32),
        log_mu_d=np.log(1.0 / mask[:-1].sum(1)).astype(np.float32),
        next_obs=obs[1:],
        next_gear_mask=mask[1:],
    )


def filled_replay(
    window: int, num_streams: int = 4, episodes: int = 3, steps: int = 40, seed: int = 0
) -> SequenceReplay:
    """A replay with ``episodes`` per stream, alternating terminal / truncated ends."""
    rng = np.random.default_rng(seed)
    rep = SequenceReplay(num_streams, num_streams * episodes * steps * 2, window, seed=seed)
    for s in range(num_streams):
        for e in range(episodes):
            end = "terminal" if e % 2 == 0 else "truncated"
            rep.add_trajectory(s, make_episode(rng, steps, end, episode_id=s * 100 + e))
    return rep
