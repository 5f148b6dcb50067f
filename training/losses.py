"""Pure loss functions of hybrid MPO + Retrace (rlax style: tensors in, tensors out).

Shapes: ``S`` states, ``M`` torque samples per state, ``G = 3`` gear commands, ``B`` windows,
``K`` transitions per window. Nothing here holds state or touches an optimiser; the
:class:`training.learner.Learner` wires these together. References: mpo_notes.md Sec. 1-3.

E-step choice: **the 3 gears are enumerated** (mpo_notes Sec. 1, second option). Each state gets
M torque samples from the target policy, and every (u_j, d) pair is scored for all three gear
commands, weighted by the target gear probabilities. Compared with joint sampling this costs 3x
the target-critic calls, but it removes all sampling noise from the gear part, makes the gear
head's M-step target an exact marginal q(d|s), and handles the shift mask exactly: a forbidden
command has pi_target(d|s) = 0 and therefore weight 0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch.nn import functional as F

__all__ = [
    "EStepOutput",
    "MStepOutput",
    "categorical_kl",
    "critic_loss",
    "e_step_enumerated",
    "gaussian_kl_mean",
    "gaussian_kl_std",
    "gaussian_log_prob",
    "inverse_softplus",
    "m_step",
    "masked_mean",
    "multiplier_from_param",
    "retrace_targets",
    "trace_coefficients",
]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


# --------------------------------------------------------------------------- helpers


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over entries where ``mask`` (same shape, 0/1 float) is 1; 0 if none."""
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


def inverse_softplus(y: float) -> float:
    """theta such that softplus(theta) = y (y > 0); used to initialise dual parameters."""
    if not y > 0:
        raise ValueError(f"inverse_softplus needs y > 0, got {y!r}")
    return y + math.log(-math.expm1(-y))


def multiplier_from_param(theta: torch.Tensor) -> torch.Tensor:
    """Dual variable value from its unconstrained parameter: softplus(theta) + 1e-8 (acme)."""
    return F.softplus(theta) + 1e-8


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(x; mean, std), elementwise with broadcasting."""
    z = (x - mean) / std
    return -0.5 * z * z - torch.log(std) - _LOG_SQRT_2PI


# --------------------------------------------------------------------------- KL terms


def gaussian_kl_mean(
    mean_target: torch.Tensor, std_target: torch.Tensor, mean_online: torch.Tensor
) -> torch.Tensor:
    """KL(N(mean_target, std_target) || N(mean_online, std_target)) = (dmu)^2 / (2 std^2).

    The decoupled mean term: the online distribution borrows the target std. Shapes ``[S]``.
    """
    return (mean_target - mean_online).pow(2) / (2.0 * std_target.pow(2))


def gaussian_kl_std(std_target: torch.Tensor, std_online: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, std_target) || N(mu, std_online)) = log(s_o/s_t) + s_t^2/(2 s_o^2) - 1/2.

    The decoupled std term: both distributions share the target mean. Shapes ``[S]``.
    """
    ratio_sq = (std_target / std_online).pow(2)
    return torch.log(std_online / std_target) + 0.5 * ratio_sq - 0.5


def categorical_kl(log_p_target: torch.Tensor, log_p_online: torch.Tensor) -> torch.Tensor:
    """KL(p_target || p_online) over the last axis: ``[S, G]`` log-probs -> ``[S]``.

    Entries with p_target == 0 (masked gear commands) contribute exactly 0, whatever
    log_p_online is there, so masked logits never produce NaN.
    """
    p = log_p_target.exp()
    terms = torch.where(p > 0, p * (log_p_target - log_p_online), torch.zeros_like(p))
    return terms.sum(-1)


# --------------------------------------------------------------------------- E-step


class EStepOutput(NamedTuple):
    """Result of :func:`e_step_enumerated`."""

    dual_loss: torch.Tensor
    """Scalar g(eta); its gradient reaches eta only (Q is detached)."""
    weights: torch.Tensor
    """[S, M, G] non-parametric q over the sample grid, sums to 1 per state, no gradient."""
    kl_q: torch.Tensor
    """[S] KL(q || pi_target) of the sample-based q (acme's kl_q_rel numerator), no gradient."""


def e_step_enumerated(
    q_values: torch.Tensor,
    log_prior_gear: torch.Tensor,
    gear_mask: torch.Tensor,
    eta: torch.Tensor,
    epsilon: float,
    state_mask: torch.Tensor,
) -> EStepOutput:
    """E-step with enumerated gears: temperature dual and sample weights.

    Over the grid of M torque samples (drawn from the target policy) x G gear commands,
    the prior is pi_target(d|s)/M and

        w_jd   = softmax_{j,d}( Q(s,u_j,d)/eta + log pi_target(d|s) )
        g(eta) = eta * eps + eta * mean_s [ logsumexp_{j,d}(Q/eta + log pi_target(d|s)) - log M ]

    which is the convex dual of max_q E_q[Q] s.t. KL(q || pi_target) <= eps (mpo_notes Sec. 1).

    Args:
      q_values: [S, M, G] target-critic values Q(s, u_j, d).
      log_prior_gear: [S, G] target-policy gear log-probabilities (masked entries ~ -1e9).
      gear_mask: [S, G] 1 where the gear command is allowed; forbidden ones get weight 0 exactly.
      eta: scalar temperature (> 0), with gradient.
      epsilon: KL bound of the E-step.
      state_mask: [S] 1 for states that enter the loss (valid, non-terminal).
    """
    s, m, g = q_values.shape
    if log_prior_gear.shape != (s, g) or gear_mask.shape != (s, g) or state_mask.shape != (s,):
        raise ValueError(
            f"shape mismatch: q_values {tuple(q_values.shape)}, log_prior_gear "
            f"{tuple(log_prior_gear.shape)}, gear_mask {tuple(gear_mask.shape)}, "
            f"state_mask {tuple(state_mask.shape)}"
        )
    q = q_values.detach()
    allowed = (gear_mask > 0.5)[:, None, :].expand(s, m, g)
    neg_inf = torch.full_like(q, -math.inf)
    prior = log_prior_gear.detach()[:, None, :]

    # Dual: gradient flows to eta only.
    logits = torch.where(allowed, q / eta + prior, neg_inf).reshape(s, m * g)
    log_norm = torch.logsumexp(logits, dim=-1) - math.log(m)  # [S]
    dual_loss = eta * epsilon + eta * masked_mean(log_norm, state_mask)

    # Weights with a detached temperature.
    with torch.no_grad():
        logits_sg = torch.where(allowed, q / eta.detach() + prior, neg_inf).reshape(s, m * g)
        log_w = torch.log_softmax(logits_sg, dim=-1)
        weights = log_w.exp().reshape(s, m, g)
        log_prior_grid = (prior - math.log(m)).expand(s, m, g).reshape(s, m * g)
        kl_terms = torch.where(
            log_w > -math.inf, log_w.exp() * (log_w - log_prior_grid), torch.zeros_like(log_w)
        )
        kl_q = kl_terms.sum(-1)
    return EStepOutput(dual_loss=dual_loss, weights=weights, kl_q=kl_q)


# --------------------------------------------------------------------------- M-step


class MStepOutput(NamedTuple):
    """Result of :func:`m_step`. Every field is a scalar tensor."""

    policy_loss: torch.Tensor
    """Weighted ML terms + sg(alpha) * KL; gradient to the actor only."""
    multiplier_loss: torch.Tensor
    """sum_k alpha_k (eps_k - sg KL_k); gradient to the alphas only."""
    nll_mean: torch.Tensor
    nll_std: torch.Tensor
    nll_gear: torch.Tensor
    kl_mean: torch.Tensor
    kl_std: torch.Tensor
    kl_gear: torch.Tensor


def m_step(
    samples: torch.Tensor,
    torque_weights: torch.Tensor,
    gear_weights: torch.Tensor,
    mean_online: torch.Tensor,
    std_online: torch.Tensor,
    log_p_gear_online: torch.Tensor,
    mean_target: torch.Tensor,
    std_target: torch.Tensor,
    log_p_gear_target: torch.Tensor,
    alpha_mean: torch.Tensor,
    alpha_std: torch.Tensor,
    alpha_gear: torch.Tensor,
    epsilon_mean: float,
    epsilon_std: float,
    epsilon_gear: float,
    state_mask: torch.Tensor,
    gear_state_mask: torch.Tensor | None = None,
) -> MStepOutput:
    """Weighted maximum likelihood with decoupled KL constraints (mpo_notes Sec. 2).

    Because pi = pi_c * pi_d, the log-likelihood and the KL split by head:
      torque mean:  -sum_j w_j log N(u_j; mean_online, std_target),  KL_mean closed form
      torque std:   -sum_j w_j log N(u_j; mean_target, std_online),  KL_std closed form
      gear:         -sum_d q(d) log pi_online(d),                    KL(pi_target || pi_online)
    where w_j = sum_d w_jd and q(d) = sum_j w_jd are the marginals of the E-step weights.
    Each KL k has its own Lagrange multiplier alpha_k: the policy sees sg(alpha_k) KL_k, the
    multiplier sees alpha_k (eps_k - sg KL_k), so a KL above its bound raises alpha_k.

    Args:
      samples: [S, M] torque samples from the target policy (no gradient).
      torque_weights: [S, M] marginal weights w_j (no gradient, sum to 1 per state).
      gear_weights: [S, G] marginal weights q(d) (no gradient, sum to 1 per state).
      mean_online, std_online: [S] online torque head.
      log_p_gear_online: [S, G] online gear log-probs (masked).
      mean_target, std_target: [S] target torque head (no gradient).
      log_p_gear_target: [S, G] target gear log-probs (no gradient, masked).
      alpha_mean, alpha_std, alpha_gear: scalar multipliers with gradient.
      epsilon_*: KL bounds.
      state_mask: [S] 1 for states entering the loss.
      gear_state_mask: [S] 1 for states whose gear head has a choice (more than one allowed
        command); the gear NLL and KL average over these only. Forced-hold states contribute
        exactly 0 to both, so averaging over all states would loosen the gear bound by the
        share of forced holds (about 12x at a 1 s decision period). None = ``state_mask``.
    """
    gsm = state_mask if gear_state_mask is None else gear_state_mask
    u = samples.detach()
    w = torque_weights.detach()
    qd = gear_weights.detach()
    mu_t = mean_target.detach()[:, None]
    sd_t = std_target.detach()[:, None]

    nll_mean = -masked_mean(
        (w * gaussian_log_prob(u, mean_online[:, None], sd_t)).sum(-1), state_mask
    )
    nll_std = -masked_mean(
        (w * gaussian_log_prob(u, mu_t, std_online[:, None])).sum(-1), state_mask
    )
    gear_terms = torch.where(qd > 0, qd * log_p_gear_online, torch.zeros_like(qd))
    nll_gear = -masked_mean(gear_terms.sum(-1), gsm)

    kl_mean = masked_mean(
        gaussian_kl_mean(mean_target.detach(), std_target.detach(), mean_online), state_mask
    )
    kl_std = masked_mean(gaussian_kl_std(std_target.detach(), std_online), state_mask)
    kl_gear = masked_mean(categorical_kl(log_p_gear_target.detach(), log_p_gear_online), gsm)

    policy_loss = (
        nll_mean
        + nll_std
        + nll_gear
        + alpha_mean.detach() * kl_mean
        + alpha_std.detach() * kl_std
        + alpha_gear.detach() * kl_gear
    )
    multiplier_loss = (
        alpha_mean * (epsilon_mean - kl_mean.detach())
        + alpha_std * (epsilon_std - kl_std.detach())
        + alpha_gear * (epsilon_gear - kl_gear.detach())
    )
    return MStepOutput(
        policy_loss=policy_loss,
        multiplier_loss=multiplier_loss,
        nll_mean=nll_mean,
        nll_std=nll_std,
        nll_gear=nll_gear,
        kl_mean=kl_mean,
        kl_std=kl_std,
        kl_gear=kl_gear,
    )


# --------------------------------------------------------------------------- Retrace


def trace_coefficients(
    log_pi_t: torch.Tensor, log_mu_t: torch.Tensor, lambda_: float, valid_t: torch.Tensor
) -> torch.Tensor:
    """Retrace traces c_t = lambda * min(1, pi(a_t|s_t) / mu(a_t|s_t)), 0 on padded steps.

    All ``[B, K]``. ``log_pi_t`` is the *target* policy's log-probability of the stored action
    (torque density + gear log-prob), ``log_mu_t`` the behaviour log-probability stored in the
    replay at acting time. The ratio is formed in log space and clipped before exp, so a tiny
    mu cannot overflow.
    """
    log_ratio = (log_pi_t - log_mu_t).clamp(max=0.0)
    return lambda_ * torch.exp(log_ratio) * valid_t


def retrace_targets(
    r_t: torch.Tensor,
    discount_t: torch.Tensor,
    q_t: torch.Tensor,
    v_tp1: torch.Tensor,
    c_t: torch.Tensor,
) -> torch.Tensor:
    """Retrace(lambda) targets by the backward recursion (Munos et al. 2016; rlax
    ``general_off_policy_returns_from_q_and_v``):

        G_{K-1} = r_{K-1} + gamma_{K-1} V(s_K)
        G_t     = r_t + gamma_t [ V(s_{t+1}) + c_{t+1} (G_{t+1} - Q(s_{t+1}, a_{t+1})) ]

    The first action of a window is never importance-weighted (``c_t[:, 0]`` is unused).

    Args (all ``[B, K]``; index t is the transition s_t -> s_{t+1}):
      r_t: rewards.
      discount_t: gamma_t = gamma * (1 - terminal_{t+1}). A terminal gives 0 (no bootstrap,
        trace cut); a truncation keeps gamma and bootstraps from V(s_{t+1}).
      q_t: target-critic Q(s_t, a_t) of the stored actions (column 0 is unused).
      v_tp1: target value V(s_{t+1}) = E_{a~pi_target} Q_target(s_{t+1}, a).
      c_t: trace coefficients of the stored actions, 0 on padded transitions: a padded
        transition t+1 therefore stops the recursion, and G_t bootstraps from V(s_{t+1}).
    Returns:
      G: [B, K] targets; entries at padded transitions are meaningless and must be masked.
    """
    if not (r_t.shape == discount_t.shape == q_t.shape == v_tp1.shape == c_t.shape):
        raise ValueError(
            "retrace_targets: all inputs must share one [B, K] shape, got "
            f"r_t {tuple(r_t.shape)}, discount_t {tuple(discount_t.shape)}, q_t "
            f"{tuple(q_t.shape)}, v_tp1 {tuple(v_tp1.shape)}, c_t {tuple(c_t.shape)}"
        )
    k = r_t.shape[-1]
    g_next = r_t[..., k - 1] + discount_t[..., k - 1] * v_tp1[..., k - 1]
    out = [g_next]
    for t in range(k - 2, -1, -1):
        g_next = r_t[..., t] + discount_t[..., t] * (
            v_tp1[..., t] + c_t[..., t + 1] * (g_next - q_t[..., t + 1])
        )
        out.append(g_next)
    return torch.stack(out[::-1], dim=-1)


def critic_loss(q: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """0.5 (Q_online - sg G)^2 averaged over valid transitions. Shapes ``[B, K]``."""
    return masked_mean(0.5 * (q - target.detach()).pow(2), valid)


def epsilon_uniform_log_probs(
    log_p: torch.Tensor, mask: torch.Tensor, epsilon: float
) -> torch.Tensor:
    """log of (1 - epsilon) p + epsilon uniform(allowed), row by row; masked entries are kept.

    The behaviour distribution of epsilon-greedy-style gear exploration: every allowed command
    keeps at least epsilon / n_allowed probability, so Retrace's ratios pi / mu stay bounded by
    n_allowed / epsilon on the gear head.
    """
    allowed = mask > 0.5
    n = allowed.sum(dim=-1, keepdim=True).clamp(min=1)
    mixed = (1.0 - epsilon) * log_p.exp() + epsilon * allowed / n
    return torch.where(allowed, torch.log(mixed), log_p)
