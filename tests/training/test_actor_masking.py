"""Actor/critic networks: masking, heads' ranges, normalisation, the fast critic path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from training_synth import OBS_MEAN, OBS_STD

from training.config import LearnerConfig
from training.learner import Learner
from training.networks import (
    GEAR_DOWN,
    GEAR_HOLD,
    GEAR_UP,
    MASKED_LOGIT,
    Actor,
    Critic,
    obs_stats_from_samples,
)


def _obs(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = OBS_MEAN + OBS_STD * rng.uniform(-3, 3, size=(n, 4))
    obs[:, 3] = rng.integers(1, 11, size=n)
    return obs.astype(np.float32)


def _learner(**kw) -> Learner:
    cfg = LearnerConfig(hidden_sizes=(32, 32, 32), **kw)
    return Learner(cfg, OBS_MEAN, OBS_STD, seed=3)


def test_masked_gear_is_never_sampled_even_when_it_is_the_preferred_one():
    learner = _learner()
    with torch.no_grad():  # make "down" overwhelmingly preferred before masking
        learner.actor.gear_head.bias[GEAR_DOWN] = 20.0
    n = 20_000
    obs = _obs(n)
    mask = np.ones((n, 3), dtype=np.float32)
    mask[:, GEAR_DOWN] = 0.0
    mask[: n // 2, GEAR_UP] = 0.0
    res = learner.act(obs, mask, deterministic=False)
    assert not np.any(res.gear_cmd == GEAR_DOWN)
    assert np.all(res.gear_cmd[: n // 2] == GEAR_HOLD)  # only hold left
    assert np.all(res.log_mu_d[: n // 2] == 0.0)  # a certain choice has log-prob 0
    assert set(np.unique(res.gear_cmd[n // 2 :])) == {GEAR_HOLD, GEAR_UP}
    det = learner.act(obs, mask, deterministic=True)
    assert not np.any(det.gear_cmd == GEAR_DOWN)


def test_masked_logits_are_exactly_the_masked_value_and_probs_zero():
    actor = Actor(OBS_MEAN, OBS_STD, hidden_sizes=(16, 16))
    obs = torch.from_numpy(_obs(100))
    mask = torch.ones(100, 3)
    mask[::2, GEAR_UP] = 0
    out = actor(obs, mask)
    assert torch.all(out.gear_logits[::2, GEAR_UP] == MASKED_LOGIT)
    assert torch.all(torch.softmax(out.gear_logits, -1)[::2, GEAR_UP] == 0.0)
    assert torch.all(out.gear_logits[1::2] > -1e3)


def test_behaviour_log_probs_match_the_policy_distribution():
    learner = _learner()
    obs = _obs(500, seed=1)
    mask = np.ones((500, 3), dtype=np.float32)
    mask[obs[:, 3] == 1, 0] = 0
    mask[obs[:, 3] == 10, 2] = 0
    res = learner.act(obs, mask, deterministic=False)
    with torch.no_grad():
        out = learner.actor(torch.from_numpy(obs), torch.from_numpy(mask))
    lp_c = torch.distributions.Normal(out.mean, out.std).log_prob(torch.from_numpy(res.torque_norm))
    lp_d = torch.log_softmax(out.gear_logits, -1).gather(
        -1, torch.from_numpy(res.gear_cmd)[:, None]
    )
    np.testing.assert_allclose(res.log_mu_c, lp_c.numpy(), atol=1e-5)
    np.testing.assert_allclose(res.log_mu_d, lp_d[:, 0].numpy(), atol=1e-6)


def test_act_is_seeded_and_rejects_bad_input():
    a, b = _learner(), _learner()
    obs, mask = _obs(64), np.ones((64, 3), dtype=np.float32)
    ra, rb = a.act(obs, mask, False), b.act(obs, mask, False)
    np.testing.assert_array_equal(ra.torque_norm, rb.torque_norm)
    np.testing.assert_array_equal(ra.gear_cmd, rb.gear_cmd)
    bad = obs.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match="row 7"):
        a.act(bad, mask, False)
    m0 = mask.copy()
    m0[3] = 0
    with pytest.raises(ValueError, match="row 3 allows no gear"):
        a.act(obs, m0, False)


def test_torque_heads_ranges():
    actor = Actor(OBS_MEAN, OBS_STD, hidden_sizes=(16,), std_min=0.05)
    with torch.no_grad():
        actor.torque_head.bias[:] = torch.tensor([50.0, -50.0])
    out = actor(torch.from_numpy(_obs(10)), torch.ones(10, 3))
    assert torch.all(out.mean <= 1.0) and torch.all(out.mean > 0.99)
    assert torch.allclose(out.std, torch.full((10,), 0.05))


def test_normalisation_is_inside_the_module_and_in_state_dict():
    actor = Actor(OBS_MEAN, OBS_STD, hidden_sizes=(8,))
    sd = actor.state_dict()
    np.testing.assert_allclose(sd["normaliser.mean"].numpy(), OBS_MEAN, rtol=1e-6)
    np.testing.assert_allclose(sd["normaliser.std"].numpy(), OBS_STD, rtol=1e-6)
    x = torch.from_numpy(_obs(4))
    np.testing.assert_allclose(
        actor.normaliser(x).numpy(), (x.numpy() - OBS_MEAN) / OBS_STD, rtol=1e-5, atol=1e-6
    )
    with pytest.raises(ValueError, match="obs_std"):
        Actor(OBS_MEAN, np.array([1.0, 0.0, 1.0, 1.0]))


def test_trunk_is_xavier_initialised():
    torch.manual_seed(0)
    actor = Actor(OBS_MEAN, OBS_STD)
    lin = actor.trunk[2]
    bound = np.sqrt(6.0 / (lin.in_features + lin.out_features))
    w = lin.weight.detach().numpy()
    assert np.abs(w).max() <= bound
    assert np.std(w) == pytest.approx(bound / np.sqrt(3.0), rel=0.02)  # uniform(-b, b)
    assert torch.all(lin.bias == 0)


def test_critic_all_gears_equals_pairwise_forward():
    critic = Critic(OBS_MEAN, OBS_STD, hidden_sizes=(32, 32, 32))
    obs = torch.from_numpy(_obs(37))
    u = torch.randn(37, 11) * 1.5  # includes values outside [-1, 1]: clipped inside
    gmask = (torch.rand(37, 3) > 0.5).float()
    gmask[:, 1] = 1.0
    fast = critic.q_all_gears(obs, u, gmask, chunk_rows=100)  # several chunks
    for d in range(3):
        ref = critic(
            obs[:, None, :].expand(37, 11, 4),
            u,
            torch.full((37, 11), d, dtype=torch.int64),
            gmask[:, None, :].expand(37, 11, 3),
        )
        torch.testing.assert_close(fast[..., d], ref, atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # in-place activations path
        torch.testing.assert_close(critic.q_all_gears(obs, u, gmask), fast, atol=1e-5, rtol=1e-5)


def test_critic_sees_the_gear_mask_and_starts_at_its_value_offset():
    """The decision phase is part of the critic's state, and its output starts at the offset."""
    torch.manual_seed(0)
    critic = Critic(OBS_MEAN, OBS_STD, hidden_sizes=(32, 32, 32), value_init=-4.5)
    obs = torch.from_numpy(_obs(64))
    u = torch.zeros(64)
    g = torch.ones(64, dtype=torch.int64)
    hold_only = torch.tensor([[0.0, 1.0, 0.0]]).expand(64, 3)
    choice = torch.ones(64, 3)
    with torch.no_grad():
        q_hold_only = critic(obs, u, g, hold_only)
        q_choice = critic(obs, u, g, choice)
        critic.out.weight.zero_()
        assert torch.allclose(critic(obs, u, g, choice), torch.full((64,), -4.5))
    assert (q_hold_only - q_choice).abs().max() > 1e-3


def test_obs_stats_from_samples_floors_std_and_names_bad_rows():
    obs = _obs(100)
    obs[:, 2] = 0.3
    mean, std = obs_stats_from_samples(obs)
    assert std[2] == pytest.approx(1e-3)
    np.testing.assert_allclose(mean, obs.mean(0), rtol=1e-6)
    obs[42, 0] = np.inf
    with pytest.raises(ValueError, match="row 42"):
        obs_stats_from_samples(obs)
