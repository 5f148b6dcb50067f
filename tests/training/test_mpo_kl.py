"""Decoupled KL terms vs torch.distributions, and the M-step's multiplier dynamics."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Normal, kl_divergence

from training import losses
from training.networks import MASKED_LOGIT


def _rand(seed: int, n: int = 64):
    g = torch.Generator().manual_seed(seed)
    mu_t = torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1
    mu_o = torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1
    sd_t = torch.rand(n, generator=g, dtype=torch.float64) * 0.9 + 0.05
    sd_o = torch.rand(n, generator=g, dtype=torch.float64) * 0.9 + 0.05
    return mu_t, mu_o, sd_t, sd_o


def test_kl_mean_matches_torch_distributions():
    mu_t, mu_o, sd_t, _ = _rand(0)
    expected = kl_divergence(Normal(mu_t, sd_t), Normal(mu_o, sd_t))
    torch.testing.assert_close(losses.gaussian_kl_mean(mu_t, sd_t, mu_o), expected)


def test_kl_std_matches_torch_distributions():
    mu_t, _, sd_t, sd_o = _rand(1)
    expected = kl_divergence(Normal(mu_t, sd_t), Normal(mu_t, sd_o))
    torch.testing.assert_close(losses.gaussian_kl_std(sd_t, sd_o), expected)


def test_gaussian_log_prob_matches_torch_distributions():
    mu, x, sd, _ = _rand(2)
    torch.testing.assert_close(losses.gaussian_log_prob(x, mu, sd), Normal(mu, sd).log_prob(x))


def test_categorical_kl_matches_torch_distributions_unmasked():
    g = torch.Generator().manual_seed(3)
    lt = torch.log_softmax(torch.randn(50, 3, generator=g, dtype=torch.float64), -1)
    lo = torch.log_softmax(torch.randn(50, 3, generator=g, dtype=torch.float64), -1)
    expected = kl_divergence(Categorical(logits=lt), Categorical(logits=lo))
    torch.testing.assert_close(losses.categorical_kl(lt, lo), expected)


def test_categorical_kl_with_masked_entries_equals_kl_over_allowed_gears():
    """Masking with the finite -1e9 logit makes masked probabilities exactly 0 in both
    policies, so the KL is the KL of the renormalised allowed-gear distributions, finite,
    with finite gradients."""
    g = torch.Generator().manual_seed(4)
    raw_t = torch.randn(40, 3, generator=g)
    raw_o = torch.randn(40, 3, generator=g, requires_grad=True)
    mask = torch.ones(40, 3)
    mask[:10, 0] = 0
    mask[10:20, 2] = 0
    mask[20:25, [0, 2]] = 0
    lt = torch.log_softmax(torch.where(mask > 0, raw_t, torch.tensor(MASKED_LOGIT)), -1)
    lo = torch.log_softmax(torch.where(mask > 0, raw_o, torch.tensor(MASKED_LOGIT)), -1)
    kl = losses.categorical_kl(lt, lo)
    for i in range(40):
        allowed = mask[i] > 0
        pt = torch.softmax(raw_t[i][allowed].double(), -1)
        po = torch.softmax(raw_o[i][allowed].double(), -1)
        expected = (pt * (pt.log() - po.log())).sum()
        assert kl[i].item() == pytest.approx(expected.item(), abs=1e-5)
    assert torch.all(kl[20:25] == 0)  # hold only: both policies are the same point mass
    kl.sum().backward()
    assert torch.isfinite(raw_o.grad).all()
    assert torch.all(raw_o.grad[mask == 0] == 0)


def _m_step(kl_scale: float):
    """An M-step where the online policy sits at a chosen distance from the target."""
    s, m = 16, 8
    g = torch.Generator().manual_seed(5)
    samples = torch.randn(s, m, generator=g)
    w = torch.softmax(torch.randn(s, m, generator=g), -1)
    qd = torch.softmax(torch.randn(s, 3, generator=g), -1)
    mu_t = torch.zeros(s)
    sd_t = torch.full((s,), 0.5)
    mu_o = (mu_t + kl_scale).requires_grad_(True)
    sd_o = (sd_t * (1 + kl_scale)).requires_grad_(True)
    lt = torch.log_softmax(torch.zeros(s, 3), -1)
    lo_raw = torch.tensor([[kl_scale * 3, 0.0, 0.0]]).repeat(s, 1).requires_grad_(True)
    alphas = [torch.tensor(1.0, requires_grad=True) for _ in range(3)]
    out = losses.m_step(
        samples, w, qd, mu_o, sd_o, torch.log_softmax(lo_raw, -1), mu_t, sd_t, lt,
        *alphas, 0.1, 1e-3, 0.1, torch.ones(s),
    )  # fmt: skip
    return out, alphas, (mu_o, sd_o, lo_raw)


def test_multipliers_rise_when_kl_exceeds_bound_and_fall_below():
    far, alphas_far, _ = _m_step(kl_scale=1.0)
    far.multiplier_loss.backward()
    assert far.kl_mean.item() > 0.1 and far.kl_std.item() > 1e-3 and far.kl_gear.item() > 0.1
    # gradient descent on alpha (alpha -= lr * grad) must increase it: grad < 0
    assert all(a.grad.item() < 0 for a in alphas_far)

    near, alphas_near, _ = _m_step(kl_scale=1e-4)
    near.multiplier_loss.backward()
    assert all(a.grad.item() > 0 for a in alphas_near)


def test_policy_loss_gradient_does_not_reach_multipliers_and_vice_versa():
    out, alphas, params = _m_step(kl_scale=0.5)
    out.policy_loss.backward(retain_graph=True)
    assert all(a.grad is None for a in alphas)
    assert all(p.grad is not None for p in params)
    for p in params:
        p.grad = None
    out.multiplier_loss.backward()
    assert all(p.grad is None for p in params)


def test_weighted_ml_moves_mean_towards_heavily_weighted_sample():
    s = 4
    samples = torch.tensor([[-1.0, -0.5, 0.0, 0.5, 1.0]]).repeat(s, 1)
    w = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0]]).repeat(s, 1)
    mu = torch.zeros(s, requires_grad=True)
    sd = torch.full((s,), 0.5, requires_grad=True)
    lt = torch.log_softmax(torch.zeros(s, 3), -1)
    lo = torch.log_softmax(torch.zeros(s, 3, requires_grad=True), -1)
    out = losses.m_step(
        samples, w, torch.full((s, 3), 1 / 3), mu, sd, lo, torch.zeros(s), torch.full((s,), 0.5),
        lt, torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0), 0.1, 1e-3, 0.1,
        torch.ones(s),
    )  # fmt: skip
    out.policy_loss.backward()
    assert torch.all(mu.grad < 0)  # descent raises the mean towards u = 1
    assert np.isfinite(out.nll_gear.item())
