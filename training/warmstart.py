"""Warm start from the paper's baseline: replay seeding, observation statistics, behaviour cloning.

Why. Learning from a random actor on CPU means thousands of updates before the truck even moves
the right way (the paper notes "the agent initially needs to learn that to overcome the resistance
forces a positive torque must be applied"). The baseline already tracks A_des and shifts
fuel-optimally for the instantaneous demand, so the run starts from it and MPO + Retrace spend
the budget on improving it:

1. :func:`collect_baseline` drives the batched env with the baseline for a number of steps
   (training traffic: lead randomisation on) and returns every transition.
2. The observations give the normalisation constants (``obs_stats_from_samples``).
3. The transitions seed the replay as off-policy data. The baseline is deterministic: its
   behaviour "density" is a Dirac, so the importance ratio pi/mu of its actions is 0. They are
   stored with ``log_mu_c = DIRAC_LOG_DENSITY`` (far above any Gaussian log-density the actor can
   produce: its std floor 0.01 caps log pi at ~3.7) and ``log_mu_d = 0`` (probability 1). The
   Retrace trace c_t = lambda min(1, pi/mu) is then ~0 from the second step on, i.e. these rows
   get the 1-step expected-SARSA target r_t + gamma V(s_t+1) (the first action of a window is
   never importance weighted), which is unbiased for the target policy. No behaviour-cloned mu
   is needed (mpo_notes Sec. 5, option c).
4. :func:`behaviour_clone` fits the actor to the baseline's actions: torque mean by MSE, the gear
   head by cross-entropy over the allowed commands, and the torque std to a fixed exploration
   level. MPO then improves this policy within its KL bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from controller.baseline import BaselineController
from plant_sim.env import VecPlantEnv
from training.networks import Actor
from training.replay import SequenceReplay, Transitions

__all__ = [
    "DIRAC_LOG_DENSITY",
    "BaselineData",
    "behaviour_clone",
    "collect_baseline",
    "final_gear_mask",
]

DIRAC_LOG_DENSITY = 30.0
"""log mu stored for a deterministic behaviour's torque: exp(log pi - 30) < 1e-11 for any
actor (log pi <= -log(0.01 sqrt(2 pi)) ~ 3.7), so the Retrace trace is cut."""

HOLD_ONLY_MASK = np.array([0.0, 1.0, 0.0], dtype=np.float32)


def final_gear_mask(n: int) -> np.ndarray:
    """Gear mask for the last state of a finished episode, which the env does not report.

    Hold is always feasible; the shift feasibility of a state that is never acted in only enters
    the bootstrap V(s_T) of a truncated episode, where restricting it to hold is a tiny bias.
    """
    return np.tile(HOLD_ONLY_MASK, (n, 1))


def next_state(
    obs: np.ndarray, mask: np.ndarray, done: np.ndarray, info: dict
) -> tuple[np.ndarray, np.ndarray]:
    """s_{t+1} and its mask per row: the final observation where an episode just ended
    (same-step autoreset returns the new episode's first observation there)."""
    next_obs = obs.astype(np.float32, copy=True)
    next_mask = mask.astype(np.float32, copy=True)
    if done.any():
        rows = np.flatnonzero(done)
        next_obs[rows] = info["final_obs"][rows]
        next_mask[rows] = HOLD_ONLY_MASK
    return next_obs, next_mask


@dataclass(frozen=True)
class BaselineData:
    """What one baseline rollout produced (arrays over all rows of all steps)."""

    obs: np.ndarray
    """[T*N, 4] observations the baseline acted on."""
    gear_mask: np.ndarray
    """[T*N, 3] float masks."""
    torque_norm: np.ndarray
    """[T*N] baseline wheel torque / torque scale, clipped to [-1, 1]."""
    gear_cmd: np.ndarray
    """[T*N] gear command index 0/1/2."""
    reward_mean: float
    """Mean per-step reward of the baseline under the run's reward weights."""
    transitions: int
    """Transitions added to the replay (0 if no replay was given)."""


def collect_baseline(
    env: VecPlantEnv,
    steps: int,
    torque_scale_nm: float,
    replay: SequenceReplay | None = None,
    seed: int = 0,
    end_truncated: bool = True,
    collision_penalty: float = 0.0,
) -> BaselineData:
    """Drive ``env`` with the baseline for ``steps`` steps from ``env.reset(seed=seed)``.

    Every transition goes into ``replay`` (if given) as off-policy data (see the module
    docstring). ``end_truncated`` flags the last step truncated for every row, so the replay's
    episodes are closed before the learner's own data follows. ``collision_penalty`` is
    subtracted from the reward of a step that ends in a collision (the env's terminal).
    """
    policy = BaselineController(spec=env.params.vehicle)
    n = env.num_envs
    policy.reset(n)
    obs, info = env.reset(seed=seed)
    mask = info["gear_mask"]
    all_obs, all_mask, all_t, all_g = [], [], [], []
    reward_sum = 0.0
    for k in range(steps):
        torque_nm, gear = policy.act(obs, mask, env.signals())
        torque_norm = np.clip(np.asarray(torque_nm, np.float64) / torque_scale_nm, -1.0, 1.0)
        gear_idx = np.asarray(gear, np.int64) + 1
        obs2, reward, term, trunc, info2 = env.step((torque_norm * torque_scale_nm, gear))
        reward = reward - collision_penalty * term  # terminal = collision
        reward_sum += float(reward.sum())
        done = term | trunc
        next_obs, next_mask = next_state(obs2, info2["gear_mask"], done, info2)
        truncated = trunc | (end_truncated and k == steps - 1)
        if replay is not None:
            replay.add(
                Transitions(
                    obs=obs.astype(np.float32),
                    gear_mask=mask.astype(np.float32),
                    torque_norm=torque_norm.astype(np.float32),
                    gear_cmd=gear_idx,
                    reward=reward.astype(np.float32),
                    terminal=term,
                    truncated=truncated,
                    log_mu_c=np.full(n, DIRAC_LOG_DENSITY, np.float32),
                    log_mu_d=np.zeros(n, np.float32),
                    next_obs=next_obs,
                    next_gear_mask=next_mask,
                )
            )
        all_obs.append(obs.astype(np.float32))
        all_mask.append(mask.astype(np.float32))
        all_t.append(torque_norm.astype(np.float32))
        all_g.append(gear_idx)
        obs, mask = obs2, info2["gear_mask"]
    return BaselineData(
        obs=np.concatenate(all_obs),
        gear_mask=np.concatenate(all_mask),
        torque_norm=np.concatenate(all_t),
        gear_cmd=np.concatenate(all_g),
        reward_mean=reward_sum / max(1, steps * n),
        transitions=steps * n if replay is not None else 0,
    )


def behaviour_clone(
    actor: Actor,
    data: BaselineData,
    steps: int,
    *,
    std_target: float,
    lr: float = 1e-3,
    batch_size: int = 1024,
    torque_unit: float = 0.003,
    shift_weight: float = 1.0,
    seed: int = 0,
) -> dict[str, float]:
    """Fit ``actor`` to the baseline's actions in place; returns the final fit figures.

    Loss = mean(((mu - T_base) / torque_unit)^2) + CE_w(gear) + ((std - std_target) / std_target)^2
    with Adam and a cosine learning-rate decay over ``steps``.

    * ``torque_unit`` (normalised torque; 0.003 ~ 160 N·m at the wheel ~ 0.02 m/s² on this
      truck) scales the torque error so that small tracking errors still carry gradient.
    * The gear cross-entropy is taken **only over states with a choice** (more than one allowed
      command). With a gear decision period of k steps, forced-hold states are (k-1)/k of the
      data; averaging over them and then re-weighting the shift classes (30x, tuned for k = 1)
      made the clone shift in ~66 % of decision states (816 shifts per ftp_hudds pass against
      the baseline's 445; reward/step -0.059 vs -0.037). Over choice states only, the classes
      are already balanced enough: ``shift_weight`` (default 1, no re-weighting) stays available.
    """
    if steps <= 0:
        return {"bc/torque_rmse": float("nan"), "bc/gear_accuracy": float("nan")}
    gen = torch.Generator().manual_seed(seed)
    obs = torch.as_tensor(data.obs)
    mask = torch.as_tensor(data.gear_mask)
    tq = torch.as_tensor(data.torque_norm)
    gear = torch.as_tensor(data.gear_cmd)
    n = obs.shape[0]
    choice = (mask > 0.5).sum(-1) > 1  # states where the gear head has a decision to make
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    class_weight = torch.tensor([shift_weight, 1.0, shift_weight])
    for _ in range(steps):
        idx = torch.randint(0, n, (min(batch_size, n),), generator=gen)
        out = actor(obs[idx], mask[idx])
        loss_t = (((out.mean - tq[idx]) / torque_unit) ** 2).mean()
        ce = torch.nn.functional.cross_entropy(
            out.gear_logits, gear[idx], weight=class_weight, reduction="none"
        )
        w_ce = class_weight[gear[idx]] * choice[idx]
        loss_g = (ce * choice[idx]).sum() / w_ce.sum().clamp_min(1.0)
        loss_s = (((out.std - std_target) / std_target) ** 2).mean()
        loss = loss_t + loss_g + loss_s
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        sl = slice(0, min(n, 50_000))
        out = actor(obs[sl], mask[sl])
        rmse = float(((out.mean - tq[sl]) ** 2).mean().sqrt())
        acc = float((out.gear_logits.argmax(-1) == gear[sl]).float().mean())
        std = float(out.std.mean())
        ch = choice[sl]
        p_shift = 1.0 - torch.softmax(out.gear_logits, -1)[:, 1]
        shift_rate = float(p_shift[ch].mean()) if bool(ch.any()) else float("nan")
        base_rate = float((gear[sl][ch] != 1).float().mean()) if bool(ch.any()) else float("nan")
    return {
        "bc/torque_rmse": rmse,
        "bc/gear_accuracy": acc,
        "bc/std_mean": std,
        "bc/p_shift_choice": shift_rate,
        "bc/baseline_shift_choice": base_rate,
    }
