"""Retrace(lambda): backward recursion vs a hand-unrolled case and vs the forward-sum form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from training_synth import OBS_MEAN, OBS_STD, make_episode

from training import losses
from training.config import LearnerConfig
from training.learner import Learner
from training.replay import SequenceReplay


def _t(x) -> torch.Tensor:
    return torch.tensor(np.asarray(x), dtype=torch.float64)


def test_three_step_window_matches_hand_unrolled_recursion():
    rng = np.random.default_rng(1)
    r, q, v = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    c = rng.uniform(0.0, 0.9, size=3)
    g = np.array([0.99, 0.99, 0.99])
    # Written out by hand from
    # G_t = r_t + g_t [V(s_{t+1}) + c_{t+1} (G_{t+1} - Q(s_{t+1}, a_{t+1}))]
    g2 = r[2] + g[2] * v[2]
    g1 = r[1] + g[1] * (v[1] + c[2] * (g2 - q[2]))
    g0 = r[0] + g[0] * (v[0] + c[1] * (g1 - q[1]))
    out = losses.retrace_targets(_t([r]), _t([g]), _t([q]), _t([v]), _t([c]))
    np.testing.assert_allclose(out.numpy()[0], [g0, g1, g2], rtol=0, atol=1e-12)


def _forward_sum_reference(r, disc, q, v, c, valid):
    """Slow reference from the sum form (paper eq. 3, per-step discounts):

    Q_ret(s_t, a_t) = Q_t + sum_{j>=t} (prod_{i=t}^{j-1} gamma_i c_{i+1}) delta_j,
    delta_j = r_j + gamma_j V(s_{j+1}) - Q_j, with the sum stopping at the window's end.
    """
    b, k = r.shape
    out = np.full((b, k), np.nan)
    for bi in range(b):
        length = int(valid[bi].sum())
        for t in range(length):
            total = q[bi, t]
            coef = 1.0
            for j in range(t, length):
                if j > t:
                    coef *= disc[bi, j - 1] * c[bi, j]
                delta = r[bi, j] + disc[bi, j] * v[bi, j] - q[bi, j]
                total += coef * delta
            out[bi, t] = total
    return out


def test_recursion_equals_forward_sum_with_terminals_and_padding():
    rng = np.random.default_rng(2)
    b, k, gamma, lam = 6, 15, 0.99, 0.9
    r = rng.normal(size=(b, k))
    q = rng.normal(size=(b, k))
    v = rng.normal(size=(b, k))
    lengths = np.array([15, 15, 7, 1, 11, 3])
    valid = (np.arange(k)[None, :] < lengths[:, None]).astype(float)
    terminal = np.zeros((b, k))
    terminal[1, 14] = 1.0  # full window ending in a terminal
    terminal[2, 6] = 1.0  # short window cut by a terminal
    # rows 4, 5 end by truncation or by the write head: gamma is kept
    log_pi = rng.normal(-1.0, 0.5, size=(b, k))
    log_mu = rng.normal(-1.0, 0.5, size=(b, k))
    c = losses.trace_coefficients(_t(log_pi), _t(log_mu), lam, _t(valid)).numpy()
    disc = gamma * (1.0 - terminal)
    got = losses.retrace_targets(_t(r), _t(disc), _t(q), _t(v), _t(c)).numpy()
    ref = _forward_sum_reference(r, disc, q, v, c, valid)
    m = valid > 0
    np.testing.assert_allclose(got[m], ref[m], rtol=0, atol=1e-10)


def test_trace_coefficients_clip_ratio_and_zero_padding():
    log_pi = _t([[0.0, -1.0, 2.0, 0.0]])
    log_mu = _t([[0.0, 0.0, 0.0, -50.0]])
    valid = _t([[1.0, 1.0, 1.0, 0.0]])
    c = losses.trace_coefficients(log_pi, log_mu, 0.9, valid).numpy()[0]
    np.testing.assert_allclose(c, [0.9, 0.9 * math.exp(-1.0), 0.9, 0.0], atol=1e-12)


def test_first_action_is_never_importance_weighted():
    rng = np.random.default_rng(3)
    r, q, v, d = (rng.normal(size=(1, 4)) for _ in range(4))
    c = rng.uniform(size=(1, 4))
    c2 = c.copy()
    c2[0, 0] = 123.0
    a = losses.retrace_targets(_t(r), _t(d), _t(q), _t(v), _t(c))
    bb = losses.retrace_targets(_t(r), _t(d), _t(q), _t(v), _t(c2))
    assert torch.equal(a, bb)
    # ...while c_1 matters
    c2[0, 1] += 0.5
    assert not torch.equal(a, losses.retrace_targets(_t(r), _t(d), _t(q), _t(v), _t(c2)))


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match=r"v_tp1 \(2, 4\)"):
        losses.retrace_targets(
            torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 4),
            torch.zeros(2, 3),
        )  # fmt: skip


@pytest.mark.parametrize("end", ["terminal", "truncated"])
def test_learner_targets_terminal_vs_truncation(end):
    """A terminal step's target is its reward; a truncated one bootstraps from V(s_{t+1})."""
    rng = np.random.default_rng(4)
    cfg = LearnerConfig(hidden_sizes=(16, 16), retrace_steps=4, num_action_samples=8)
    learner = Learner(cfg, OBS_MEAN, OBS_STD, seed=0)
    rep = SequenceReplay(1, 1000, window_steps=4, seed=0)
    rep.add_trajectory(0, make_episode(rng, 3, end))
    batch = rep.sample(16)
    out = learner.critic_targets(batch)
    # every window ends at the episode's last step (index 2 - start)
    for i in range(batch.num_windows):
        last = int(batch.valid[i].sum()) - 1
        r = batch.reward[i, last]
        g = out["targets"][i, last]
        if end == "terminal":
            assert batch.terminal[i, last] == 1.0 and batch.truncated[i, last] == 0.0
            assert out["discount_t"][i, last] == 0.0
            assert g == pytest.approx(r, abs=1e-7)
        else:
            assert batch.terminal[i, last] == 0.0 and batch.truncated[i, last] == 1.0
            assert out["discount_t"][i, last] == pytest.approx(cfg.discount)
            expected = r + cfg.discount * out["v_tp1"][i, last]
            assert g == pytest.approx(expected, abs=1e-6)
            assert abs(out["v_tp1"][i, last]) > 1e-6  # the bootstrap really contributes
