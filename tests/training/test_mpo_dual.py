"""E-step temperature dual (gears enumerated) against a brute-force grid minimum."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.special import logsumexp

from training import losses

EPS = 0.1


def _problem(seed: int = 0, s: int = 7, m: int = 5):
    rng = np.random.default_rng(seed)
    q = rng.normal(0.0, 1.5, size=(s, m, 3))
    mask = np.ones((s, 3))
    mask[0, 0] = 0.0  # first gear: no downshift
    mask[1, 2] = 0.0  # top gear: no upshift
    mask[2, [0, 2]] = 0.0  # during a shift: hold only
    logits = rng.normal(size=(s, 3))
    logits = np.where(mask > 0, logits, -1e9)
    log_prior = logits - logsumexp(logits, axis=1, keepdims=True)
    state_mask = np.ones(s)
    state_mask[-1] = 0.0  # a padded state must not count
    return q, log_prior, mask, state_mask


def _dual_reference(eta: float, q, log_prior, mask, state_mask, eps=EPS) -> float:
    """g(eta) = eta eps + eta mean_s log((1/M) sum_j sum_d pi(d|s) exp(Q/eta)), slow loops."""
    s, m, _ = q.shape
    vals = []
    for i in range(s):
        if state_mask[i] == 0:
            continue
        terms = [
            q[i, j, d] / eta + log_prior[i, d] for j in range(m) for d in range(3) if mask[i, d]
        ]
        vals.append(logsumexp(terms) - math.log(m))
    return eta * eps + eta * float(np.mean(vals))


def _dual_torch(eta: float, q, log_prior, mask, state_mask) -> losses.EStepOutput:
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    return losses.e_step_enumerated(
        t(q), t(log_prior), t(mask), torch.tensor(eta, dtype=torch.float64), EPS, t(state_mask)
    )


def test_dual_value_matches_reference_formula():
    q, lp, mask, sm = _problem()
    for eta in (0.05, 0.3, 1.0, 7.0, 100.0):
        got = _dual_torch(eta, q, lp, mask, sm).dual_loss.item()
        assert got == pytest.approx(_dual_reference(eta, q, lp, mask, sm), rel=1e-10)


def test_gradient_descent_on_dual_finds_the_grid_minimum():
    q, lp, mask, sm = _problem()
    grid = np.logspace(-3, 3, 4001)
    # brute force over the grid, vectorised numpy (the loop reference is checked above)
    z = q[None] / grid[:, None, None, None] + lp[None, :, None, :]  # [E, S, M, G]
    z = np.where(mask[None, :, None, :] > 0, z, -np.inf).reshape(len(grid), q.shape[0], -1)
    per_state = logsumexp(z, axis=-1) - math.log(q.shape[1])
    values = grid * EPS + grid * (per_state * sm).sum(-1) / sm.sum()
    assert values[100] == pytest.approx(_dual_reference(grid[100], q, lp, mask, sm), rel=1e-10)
    i_best = int(np.argmin(values))
    assert 0 < i_best < len(grid) - 1, "minimum must be interior for this test to mean anything"
    eta_grid = grid[i_best]

    theta = torch.tensor(losses.inverse_softplus(1.0), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=200, line_search_fn="strong_wolfe")
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731

    def closure() -> torch.Tensor:
        opt.zero_grad()
        eta = losses.multiplier_from_param(theta)
        loss = losses.e_step_enumerated(t(q), t(lp), t(mask), eta, EPS, t(sm)).dual_loss
        loss.backward()
        return loss

    opt.step(closure)
    eta_opt = losses.multiplier_from_param(theta).item()
    step = grid[i_best + 1] / grid[i_best]
    assert eta_grid / step <= eta_opt <= eta_grid * step
    assert _dual_reference(eta_opt, q, lp, mask, sm) <= values[i_best] + 1e-9


def test_kl_of_q_equals_epsilon_at_the_optimum():
    """dg/deta = eps - mean KL(q || pi_target): the optimal temperature makes the bound tight."""
    q, lp, mask, sm = _problem(seed=5)
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(
        lambda le: _dual_reference(math.exp(le), q, lp, mask, sm),
        bounds=(-7, 7),
        method="bounded",
        options={"xatol": 1e-10},
    )
    out = _dual_torch(math.exp(res.x), q, lp, mask, sm)
    kl = (out.kl_q.numpy() * sm).sum() / sm.sum()
    assert kl == pytest.approx(EPS, rel=1e-4)


def test_weights_are_normalised_and_zero_on_masked_gears():
    q, lp, mask, sm = _problem()
    w = _dual_torch(0.5, q, lp, mask, sm).weights.numpy()
    np.testing.assert_allclose(w.sum(axis=(1, 2)), 1.0, atol=1e-12)
    assert np.all(w[0, :, 0] == 0.0)
    assert np.all(w[1, :, 2] == 0.0)
    assert np.all(w[2, :, [0, 2]] == 0.0)
    assert np.all(w[mask[:, None, :].repeat(q.shape[1], 1) > 0] > 0)


def test_weights_match_softmax_of_q_over_eta_plus_log_prior():
    q, lp, mask, sm = _problem()
    eta = 0.7
    w = _dual_torch(eta, q, lp, mask, sm).weights.numpy()
    for i in range(q.shape[0]):
        z = q[i] / eta + lp[i][None, :]
        z = np.where(mask[i][None, :] > 0, z, -np.inf)
        expected = np.exp(z - logsumexp(z))
        np.testing.assert_allclose(w[i], expected, atol=1e-12)


def test_dual_is_finite_for_tiny_eta_with_masked_gears():
    q, lp, mask, sm = _problem()
    q = q * 100.0
    out = _dual_torch(1e-3, q, lp, mask, sm)
    assert math.isfinite(out.dual_loss.item())
    assert np.isfinite(out.weights.numpy()).all()
