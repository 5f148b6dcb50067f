"""The hybrid MPO + Retrace learner: networks, target networks, optimisers, one update step.

Environment-independent: it takes :class:`training.replay.SequenceBatch` windows and numpy
observations, and knows nothing about the simulator or the bus.

One :meth:`Learner.update` (mpo_notes Sec. 1-3), with S = B (K+1) states:

1. Target actor at all S states -> mean, std, gear log-probs; M torque samples per state.
2. Target critic on every (sample, gear) pair -> Q [S, M, 3];
   V(s) = sum_d pi_target(d|s) mean_j Q(s, u_j, d) (exact over the gear).
3. Retrace targets over each window from the stored behaviour log-probs, target Q and V;
   critic step on 0.5 (Q_online - G)^2 over valid transitions.
4. E-step: temperature dual and weights over the M x 3 grid (gears enumerated).
5. M-step: weighted ML with decoupled KL(mean), KL(std), KL(gear), each with its own alpha;
   actor step (actor optimiser) and dual step (a separate optimiser over eta and the alphas,
   built from ``dual_lr`` - mpo_notes pitfall 2), then the dual parameters are clamped to
   their floors.
6. Target networks: hard copy every ``target_update_period`` updates (default, acme) or Polyak.

Policy-loss states are all real states of each window except terminal ones (no action is ever
taken there); padded states are masked everywhere.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from training import losses
from training.config import LearnerConfig
from training.networks import OBS_DIM, Actor, ActorOutput, Critic
from training.replay import SequenceBatch

__all__ = ["ActResult", "Learner"]


@dataclass(frozen=True)
class ActResult:
    """Actions for N vehicles plus what the replay needs for off-policy correction."""

    torque_norm: np.ndarray
    """[N] float32 torque, normalised, unclipped sample (or the mean if deterministic).
    Physical wheel torque = clip(torque_norm, -1, 1) * torque_scale_nm."""
    gear_cmd: np.ndarray
    """[N] int64 gear command index 0 down / 1 hold / 2 up (u_g = gear_cmd - 1)."""
    log_mu_c: np.ndarray
    """[N] float32 log-density of torque_norm under the acting Gaussian."""
    log_mu_d: np.ndarray
    """[N] float32 log-probability of gear_cmd under the acting categorical."""


class _Duals(nn.Module):
    """Unconstrained parameters of eta and the three alphas (value = softplus(theta) + 1e-8)."""

    def __init__(self, cfg: LearnerConfig) -> None:
        super().__init__()
        a = losses.inverse_softplus(cfg.alpha_init)
        self.theta_eta = nn.Parameter(torch.tensor(losses.inverse_softplus(cfg.eta_init)))
        self.theta_alpha_mean = nn.Parameter(torch.tensor(a))
        self.theta_alpha_std = nn.Parameter(torch.tensor(a))
        self.theta_alpha_gear = nn.Parameter(torch.tensor(a))
        self._eta_floor = losses.inverse_softplus(cfg.eta_min)
        self._alpha_floor = losses.inverse_softplus(cfg.alpha_min)

    def clamp_(self) -> None:
        """Project onto the floors after each dual step (mpo_notes Sec. 2 / pitfall 5)."""
        with torch.no_grad():
            self.theta_eta.clamp_(min=self._eta_floor)
            for p in (self.theta_alpha_mean, self.theta_alpha_std, self.theta_alpha_gear):
                p.clamp_(min=self._alpha_floor)


def _to_tensor(x: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.as_tensor(np.ascontiguousarray(x)).to(dtype)


@dataclass(frozen=True)
class _Evaluation:
    """Target-network quantities of one batch (no gradient). S = B (K+1) states."""

    obs_flat: torch.Tensor  # [S, 4]
    gmask_flat: torch.Tensor  # [S, 3]
    target: ActorOutput  # target actor at all S states
    log_p_gear_target: torch.Tensor  # [S, 3]
    samples: torch.Tensor  # [S, M] torque samples from the target policy
    q_grid: torch.Tensor  # [S, M, 3] target critic on every (sample, gear)
    v: torch.Tensor  # [B, K+1] V(s) = E_{pi_target} Q_target
    q_taken: torch.Tensor  # [B, K] Q_target(s_t, a_t)
    c_t: torch.Tensor  # [B, K] trace coefficients
    discount_t: torch.Tensor  # [B, K]
    targets: torch.Tensor  # [B, K] Retrace targets


class Learner:
    """Hybrid MPO + Retrace learner.

    Args:
      config: hyper-parameters (see :mod:`training.config`).
      obs_mean, obs_std: [4] observation normalisation constants in physical units, e.g. from
        :func:`training.networks.obs_stats_from_samples` on a baseline rollout. They become
        buffers of the actor and critic, and later part of the exported policy.
      seed: seeds network initialisation and the two sampling generators (acting, learning).
      num_threads: if given, ``torch.set_num_threads`` (process-wide; 2 on this machine).
    """

    def __init__(
        self,
        config: LearnerConfig,
        obs_mean: np.ndarray,
        obs_std: np.ndarray,
        seed: int = 0,
        num_threads: int | None = None,
    ) -> None:
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        self.config = config
        self.seed = int(seed)
        init_gen = torch.Generator().manual_seed(self.seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=init_gen)))
            self.actor = Actor(
                obs_mean,
                obs_std,
                hidden_sizes=config.hidden_sizes,
                std_min=config.std_min,
                hold_logit_init=config.hold_logit_init,
            )
            self.critic = Critic(obs_mean, obs_std, hidden_sizes=config.hidden_sizes)
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.duals = _Duals(config)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        # Separate optimiser, lr from dual_lr only (mpo_notes pitfall 2).
        self.dual_optimizer = torch.optim.Adam(self.duals.parameters(), lr=config.dual_lr)
        self.learn_generator = torch.Generator().manual_seed(self.seed + 1)
        self.act_generator = torch.Generator().manual_seed(self.seed + 2)
        self.num_updates = 0

    def set_value_offset(self, value: float) -> None:
        """Start the critic and its target at ``value`` (e.g. r_mean / (1 - gamma) of the
        warm-start data), see :meth:`training.networks.Critic.set_value_offset`."""
        self.critic.set_value_offset(value)
        self.target_critic.set_value_offset(value)

    # ------------------------------------------------------------------ acting

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        gear_mask: np.ndarray,
        deterministic: bool,
        gear_explore: float = 0.0,
    ) -> ActResult:
        """Actions from the online actor for ``obs [N, 4]`` (physical) and ``gear_mask [N, 3]``.

        Stochastic: torque ~ N(mean, std) (unclipped), gear ~ Cat(masked softmax); the returned
        log-probabilities are the behaviour log mu to store in the replay. Deterministic:
        torque = mean, gear = most probable allowed command; the log-probabilities are then
        those of that action under the stochastic policy, and such data must not be used as
        behaviour data for Retrace (a deterministic behaviour has no density).

        ``gear_explore`` = epsilon > 0 samples the gear from the mixture (1 - epsilon) policy +
        epsilon uniform over the allowed commands, and log mu_d is the mixture's, so Retrace
        corrects for it exactly. It makes the behaviour visit states the policy would avoid (a
        truck held in gear too long), whose cost the critic cannot otherwise learn.
        """
        obs = np.asarray(obs, dtype=np.float32)
        gear_mask = np.asarray(gear_mask, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM:
            raise ValueError(f"act: obs must have shape [N, {OBS_DIM}], got {obs.shape}")
        if gear_mask.shape != (obs.shape[0], 3):
            raise ValueError(
                f"act: gear_mask must have shape [{obs.shape[0]}, 3], got {gear_mask.shape}"
            )
        bad = ~np.isfinite(obs).all(axis=1)
        if bad.any():
            r = int(np.flatnonzero(bad)[0])
            raise ValueError(f"act: obs row {r} is not finite: {obs[r].tolist()}")
        none = (gear_mask > 0.5).sum(axis=1) == 0
        if none.any():
            r = int(np.flatnonzero(none)[0])
            raise ValueError(
                f"act: gear_mask row {r} allows no gear command: {gear_mask[r].tolist()}"
            )
        if not 0.0 <= gear_explore < 1.0:
            raise ValueError(f"act: gear_explore={gear_explore!r} must be in [0, 1)")
        out = self.actor(_to_tensor(obs), _to_tensor(gear_mask))
        log_p_gear = torch.log_softmax(out.gear_logits, dim=-1)
        if gear_explore > 0.0 and not deterministic:
            log_p_gear = losses.epsilon_uniform_log_probs(
                log_p_gear, _to_tensor(gear_mask), gear_explore
            )
        if deterministic:
            torque = out.mean
            gear = torch.argmax(out.gear_logits, dim=-1)
        else:
            noise = torch.randn(out.mean.shape, generator=self.act_generator)
            torque = out.mean + out.std * noise
            gear = torch.multinomial(log_p_gear.exp(), 1, generator=self.act_generator)[:, 0]
        log_mu_c = losses.gaussian_log_prob(torque, out.mean, out.std)
        log_mu_d = log_p_gear.gather(-1, gear[:, None])[:, 0]
        return ActResult(
            torque_norm=torque.numpy().astype(np.float32),
            gear_cmd=gear.numpy().astype(np.int64),
            log_mu_c=log_mu_c.numpy().astype(np.float32),
            log_mu_d=log_mu_d.numpy().astype(np.float32),
        )

    # ------------------------------------------------------------------ learning

    def _tensors(self, batch: SequenceBatch) -> dict[str, torch.Tensor]:
        b, k = batch.reward.shape
        if batch.obs.shape != (b, k + 1, OBS_DIM):
            raise ValueError(f"batch.obs shape {batch.obs.shape} != {(b, k + 1, OBS_DIM)}")
        if batch.gear_mask.shape != (b, k + 1, 3):
            raise ValueError(f"batch.gear_mask shape {batch.gear_mask.shape} != {(b, k + 1, 3)}")
        return {
            "obs": _to_tensor(batch.obs),
            "gear_mask": _to_tensor(batch.gear_mask),
            "torque": _to_tensor(batch.torque_norm),
            "gear": _to_tensor(batch.gear_cmd, torch.int64),
            "reward": _to_tensor(batch.reward),
            "terminal": _to_tensor(batch.terminal),
            "valid": _to_tensor(batch.valid),
            "state_valid": _to_tensor(batch.state_valid),
            "log_mu": _to_tensor(batch.log_mu_c) + _to_tensor(batch.log_mu_d),
        }

    @torch.no_grad()
    def _evaluate(self, x: dict[str, torch.Tensor], generator: torch.Generator) -> _Evaluation:
        """Steps 1-3: target-policy samples, target-critic grid, V and Retrace targets."""
        cfg = self.config
        b, k = x["reward"].shape
        s_count = b * (k + 1)
        obs_flat = x["obs"].reshape(s_count, OBS_DIM)
        gmask_flat = x["gear_mask"].reshape(s_count, 3)
        tgt = self.target_actor(obs_flat, gmask_flat)
        log_p_gear_tgt = torch.log_softmax(tgt.gear_logits, dim=-1)  # [S, 3]
        noise = torch.randn((s_count, cfg.num_action_samples), generator=generator)
        samples = tgt.mean[:, None] + tgt.std[:, None] * noise  # [S, M]
        q_grid = self.target_critic.q_all_gears(obs_flat, samples, gmask_flat)  # [S, M, 3]
        v = (log_p_gear_tgt.exp() * q_grid.mean(dim=1)).sum(-1).reshape(b, k + 1)

        torque, gear = x["torque"], x["gear"]
        q_taken = self.target_critic(x["obs"][:, :k], torque, gear, x["gear_mask"][:, :k])
        mean_t = tgt.mean.reshape(b, k + 1)[:, :k]
        std_t = tgt.std.reshape(b, k + 1)[:, :k]
        log_pd_t = log_p_gear_tgt.reshape(b, k + 1, 3)[:, :k]
        log_pi_t = losses.gaussian_log_prob(torque, mean_t, std_t) + log_pd_t.gather(
            -1, gear[..., None]
        ).squeeze(-1)
        c_t = losses.trace_coefficients(log_pi_t, x["log_mu"], cfg.retrace_lambda, x["valid"])
        discount_t = cfg.discount * (1.0 - x["terminal"])  # truncation keeps gamma
        targets = losses.retrace_targets(x["reward"], discount_t, q_taken, v[:, 1:], c_t)
        return _Evaluation(
            obs_flat=obs_flat,
            gmask_flat=gmask_flat,
            target=tgt,
            log_p_gear_target=log_p_gear_tgt,
            samples=samples,
            q_grid=q_grid,
            v=v,
            q_taken=q_taken,
            c_t=c_t,
            discount_t=discount_t,
            targets=targets,
        )

    def critic_targets(self, batch: SequenceBatch, seed: int = 0) -> dict[str, np.ndarray]:
        """Retrace targets for ``batch`` without learning (diagnostics, tests).

        Uses its own generator seeded with ``seed``, so the learner's state is untouched.
        Returns ``targets``, ``v_tp1``, ``q_taken``, ``c_t``, ``discount_t``, all ``[B, K]``.
        """
        ev = self._evaluate(self._tensors(batch), torch.Generator().manual_seed(seed))
        return {
            "targets": ev.targets.numpy(),
            "v_tp1": ev.v[:, 1:].numpy(),
            "q_taken": ev.q_taken.numpy(),
            "c_t": ev.c_t.numpy(),
            "discount_t": ev.discount_t.numpy(),
        }

    def update(self, batch: SequenceBatch) -> dict[str, float]:
        """One learner step on ``batch``; returns namespaced scalar metrics."""
        cfg = self.config
        x = self._tensors(batch)
        b, k = x["reward"].shape
        s_count = b * (k + 1)
        ev = self._evaluate(x, self.learn_generator)
        obs_flat, gmask_flat, tgt = ev.obs_flat, ev.gmask_flat, ev.target
        log_p_gear_tgt, samples, q_grid = ev.log_p_gear_target, ev.samples, ev.q_grid
        c_t, g_t = ev.c_t, ev.targets
        torque, gear, valid = x["torque"], x["gear"], x["valid"]
        terminal, state_valid = x["terminal"], x["state_valid"]
        obs_t = x["obs"][:, :k]

        q_online = self.critic(obs_t, torque, gear, x["gear_mask"][:, :k])
        loss_critic = losses.critic_loss(q_online, g_t, valid)
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss_critic.backward()
        critic_grad_norm = self._clip(self.critic.parameters())
        self.critic_optimizer.step()

        # ---- 4. E-step
        policy_state_mask = state_valid.clone()
        policy_state_mask[:, 1:] *= 1.0 - terminal
        psm = policy_state_mask.reshape(s_count)
        eta = losses.multiplier_from_param(self.duals.theta_eta)
        e_out = losses.e_step_enumerated(
            q_grid, log_p_gear_tgt, gmask_flat, eta, cfg.epsilon_eta, psm
        )

        # ---- 5. M-step
        online = self.actor(obs_flat, gmask_flat)
        alpha_mean = losses.multiplier_from_param(self.duals.theta_alpha_mean)
        alpha_std = losses.multiplier_from_param(self.duals.theta_alpha_std)
        alpha_gear = losses.multiplier_from_param(self.duals.theta_alpha_gear)
        m_out = losses.m_step(
            samples=samples,
            torque_weights=e_out.weights.sum(-1),
            gear_weights=e_out.weights.sum(1),
            mean_online=online.mean,
            std_online=online.std,
            log_p_gear_online=torch.log_softmax(online.gear_logits, dim=-1),
            mean_target=tgt.mean,
            std_target=tgt.std,
            log_p_gear_target=log_p_gear_tgt,
            alpha_mean=alpha_mean,
            alpha_std=alpha_std,
            alpha_gear=alpha_gear,
            epsilon_mean=cfg.epsilon_mean,
            epsilon_std=cfg.epsilon_std,
            epsilon_gear=cfg.epsilon_gear,
            state_mask=psm,
            gear_state_mask=psm * ((gmask_flat > 0.5).sum(-1) > 1).to(psm.dtype),
        )
        loss_dual = m_out.multiplier_loss + e_out.dual_loss
        self.actor_optimizer.zero_grad(set_to_none=True)
        self.dual_optimizer.zero_grad(set_to_none=True)
        (m_out.policy_loss + loss_dual).backward()
        actor_grad_norm = self._clip(self.actor.parameters())
        self.actor_optimizer.step()
        self.dual_optimizer.step()
        self.duals.clamp_()

        # ---- 6. targets
        self.num_updates += 1
        self._update_targets()

        with torch.no_grad():
            n_states = psm.sum().clamp_min(1.0)
            kl_q = (e_out.kl_q * psm).sum() / n_states
            gear_probs = torch.softmax(online.gear_logits, dim=-1)
            entropy = -(
                torch.where(
                    gear_probs > 0, gear_probs * gear_probs.log(), torch.zeros_like(gear_probs)
                )
            ).sum(-1)
            q_valid = q_grid.reshape(s_count, -1)
            metrics = {
                "losses/critic": loss_critic.item(),
                "losses/policy": m_out.policy_loss.item(),
                "losses/dual": loss_dual.item(),
                "losses/nll_mean": m_out.nll_mean.item(),
                "losses/nll_std": m_out.nll_std.item(),
                "losses/nll_gear": m_out.nll_gear.item(),
                "mpo/eta": eta.item(),
                "mpo/alpha_mean": alpha_mean.item(),
                "mpo/alpha_std": alpha_std.item(),
                "mpo/alpha_gear": alpha_gear.item(),
                "mpo/kl_mean": m_out.kl_mean.item(),
                "mpo/kl_std": m_out.kl_std.item(),
                "mpo/kl_gear": m_out.kl_gear.item(),
                "mpo/kl_mean_rel": m_out.kl_mean.item() / cfg.epsilon_mean,
                "mpo/kl_std_rel": m_out.kl_std.item() / cfg.epsilon_std,
                "mpo/kl_gear_rel": m_out.kl_gear.item() / cfg.epsilon_gear,
                "mpo/kl_q_rel": kl_q.item() / cfg.epsilon_eta,
                "critic/q_mean": losses.masked_mean(q_online.detach(), valid).item(),
                "critic/target_mean": losses.masked_mean(g_t, valid).item(),
                "critic/q_sample_min": (q_valid.min(-1).values * psm).sum().item()
                / n_states.item(),
                "critic/q_sample_max": (q_valid.max(-1).values * psm).sum().item()
                / n_states.item(),
                "retrace/c_mean": losses.masked_mean(c_t[:, 1:], valid[:, 1:]).item()
                if k > 1
                else math.nan,
                "policy/std_mean": ((online.std.detach() * psm).sum() / n_states).item(),
                "policy/gear_entropy": ((entropy * psm).sum() / n_states).item(),
                "grad/critic_norm": critic_grad_norm,
                "grad/actor_norm": actor_grad_norm,
                "train/updates": float(self.num_updates),
                "train/valid_transitions": valid.sum().item(),
            }
        return metrics

    def _clip(self, params: Any) -> float:
        params = [p for p in params if p.grad is not None]
        if self.config.grad_clip_norm > 0:
            return float(nn.utils.clip_grad_norm_(params, self.config.grad_clip_norm))
        return float(torch.norm(torch.stack([p.grad.norm() for p in params])))

    def _update_targets(self) -> None:
        cfg = self.config
        pairs = ((self.actor, self.target_actor), (self.critic, self.target_critic))
        if cfg.target_update == "hard":
            if self.num_updates % cfg.target_update_period == 0:
                for online, target in pairs:
                    target.load_state_dict(online.state_dict())
        else:
            with torch.no_grad():
                for online, target in pairs:
                    for p_t, p in zip(target.parameters(), online.parameters(), strict=True):
                        p_t.lerp_(p, cfg.target_tau)

    # ------------------------------------------------------------------ checkpoints

    @property
    def duals_values(self) -> dict[str, float]:
        """Current eta and alphas (values, not parameters)."""
        d = self.duals
        f = losses.multiplier_from_param
        return {
            "eta": f(d.theta_eta).item(),
            "alpha_mean": f(d.theta_alpha_mean).item(),
            "alpha_std": f(d.theta_alpha_std).item(),
            "alpha_gear": f(d.theta_alpha_gear).item(),
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume bit-exactly: networks, targets, duals, optimisers,
        generator states, update count, config and seed. Loadable with
        ``torch.load(path, weights_only=True)``."""
        return {
            "format": "ecoshift.learner/1",
            "config": self.config.to_dict(),
            "seed": self.seed,
            "num_updates": self.num_updates,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target_actor": self.target_actor.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "duals": self.duals.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "dual_optimizer": self.dual_optimizer.state_dict(),
            "learn_generator": self.learn_generator.get_state(),
            "act_generator": self.act_generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict`. The checkpoint's config must equal this one's."""
        if state.get("format") != "ecoshift.learner/1":
            raise ValueError(f"not an ecoshift learner checkpoint (format={state.get('format')!r})")
        ckpt_cfg = LearnerConfig.from_dict(state["config"])
        if ckpt_cfg != self.config:
            diff = {
                k: (v, getattr(self.config, k))
                for k, v in ckpt_cfg.to_dict().items()
                if v != self.config.to_dict()[k]
            }
            raise ValueError(f"checkpoint config differs (checkpoint, current): {diff}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.target_critic.load_state_dict(state["target_critic"])
        self.duals.load_state_dict(state["duals"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.dual_optimizer.load_state_dict(state["dual_optimizer"])
        self.learn_generator.set_state(state["learn_generator"])
        self.act_generator.set_state(state["act_generator"])
        self.num_updates = int(state["num_updates"])
        self.seed = int(state["seed"])

    @classmethod
    def from_state_dict(cls, state: dict[str, Any], num_threads: int | None = None) -> Learner:
        """Rebuild a learner (config, normalisation, weights) from a checkpoint alone."""
        cfg = LearnerConfig.from_dict(state["config"])
        norm = state["actor"]
        learner = cls(
            cfg,
            norm["normaliser.mean"].numpy(),
            norm["normaliser.std"].numpy(),
            seed=int(state["seed"]),
            num_threads=num_threads,
        )
        learner.load_state_dict(state)
        return learner
