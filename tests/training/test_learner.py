"""Learner: update runs, the critic fits a fixed batch, exact resume, optimiser wiring."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from training_synth import OBS_MEAN, OBS_STD, filled_replay

from training.checkpoint import load_checkpoint, restore_replay, save_checkpoint
from training.learner import Learner
from training.replay import SequenceReplay


def test_update_returns_finite_namespaced_metrics(small_config):
    rep = filled_replay(window=small_config.retrace_steps)
    learner = Learner(small_config, OBS_MEAN, OBS_STD, seed=0)
    m = learner.update(rep.sample(small_config.sequences_per_batch))
    for key in (
        "losses/critic",
        "losses/policy",
        "losses/dual",
        "mpo/eta",
        "mpo/alpha_mean",
        "mpo/alpha_std",
        "mpo/alpha_gear",
        "mpo/kl_mean",
        "mpo/kl_std",
        "mpo/kl_gear",
        "mpo/kl_q_rel",
        "retrace/c_mean",
    ):
        assert key in m and math.isfinite(m[key]), key
    assert all("/" in k for k in m)
    assert m["train/updates"] == 1.0


def test_critic_loss_decreases_on_a_fixed_batch(small_config):
    rep = filled_replay(window=small_config.retrace_steps)
    batch = rep.sample(small_config.sequences_per_batch)
    learner = Learner(small_config, OBS_MEAN, OBS_STD, seed=1)
    losses = [learner.update(batch)["losses/critic"] for _ in range(60)]
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])


def test_save_resume_gives_identical_next_update(tmp_path, small_config):
    rep = filled_replay(window=small_config.retrace_steps)
    a = Learner(small_config, OBS_MEAN, OBS_STD, seed=2)
    for _ in range(3):
        a.update(rep.sample(small_config.sequences_per_batch))
    path = save_checkpoint(tmp_path / "ckpt.pt", a, rep, run={"seed": 2, "preset": "test"})

    payload = load_checkpoint(path)
    b = Learner.from_state_dict(payload["learner"])
    rep_b = SequenceReplay(rep.num_streams, rep.num_streams * rep.capacity_per_stream, 5, seed=9)
    assert restore_replay(payload, rep_b)
    assert payload["run"] == {"seed": 2, "preset": "test"}

    ma = a.update(rep.sample(small_config.sequences_per_batch))
    mb = b.update(rep_b.sample(small_config.sequences_per_batch))
    assert ma == mb
    for (na, pa), (nb, pb) in zip(
        a.actor.state_dict().items(), b.actor.state_dict().items(), strict=True
    ):
        assert na == nb and torch.equal(pa, pb), na
    for pa, pb in zip(a.critic.parameters(), b.critic.parameters(), strict=True):
        assert torch.equal(pa, pb)
    obs = rep.sample(4).obs[:, 0]
    mask = np.ones((4, 3), dtype=np.float32)
    ra, rb = a.act(obs, mask, False), b.act(obs, mask, False)
    np.testing.assert_array_equal(ra.torque_norm, rb.torque_norm)


def test_resume_refuses_a_different_config(small_config):
    a = Learner(small_config, OBS_MEAN, OBS_STD)
    b = Learner(replace(small_config, actor_lr=3e-4), OBS_MEAN, OBS_STD)
    with pytest.raises(ValueError, match="actor_lr"):
        b.load_state_dict(a.state_dict())


def test_dual_optimizer_is_separate_with_its_own_lr(small_config):
    """mpo_notes pitfall 2: the dual lr must not silently become the actor lr."""
    learner = Learner(small_config, OBS_MEAN, OBS_STD)
    assert learner.dual_optimizer.param_groups[0]["lr"] == small_config.dual_lr
    assert learner.actor_optimizer.param_groups[0]["lr"] == small_config.actor_lr
    assert learner.critic_optimizer.param_groups[0]["lr"] == small_config.critic_lr
    dual_ids = {id(p) for g in learner.dual_optimizer.param_groups for p in g["params"]}
    actor_ids = {id(p) for g in learner.actor_optimizer.param_groups for p in g["params"]}
    assert dual_ids == {id(p) for p in learner.duals.parameters()} and len(dual_ids) == 4
    assert not dual_ids & actor_ids


def test_initial_duals_and_floors(small_config):
    cfg = replace(small_config, alpha_init=10.0, eta_init=2.0, alpha_min=1e-3, dual_lr=50.0)
    learner = Learner(cfg, OBS_MEAN, OBS_STD)
    v = learner.duals_values
    assert v["eta"] == pytest.approx(2.0, rel=1e-6)
    assert v["alpha_mean"] == v["alpha_std"] == v["alpha_gear"] == pytest.approx(10.0, rel=1e-6)
    # an absurd dual lr pushes the alphas down (KLs are below their bounds at the start)
    rep = filled_replay(window=cfg.retrace_steps)
    for _ in range(3):
        learner.update(rep.sample(cfg.sequences_per_batch))
    v = learner.duals_values
    assert min(v["alpha_mean"], v["alpha_std"], v["alpha_gear"]) >= 1e-3 * (1 - 1e-6)
    assert v["eta"] >= cfg.eta_min * (1 - 1e-6)


def test_hard_target_copy_happens_on_the_period(small_config):
    cfg = replace(small_config, target_update="hard", target_update_period=3)
    rep = filled_replay(window=cfg.retrace_steps)
    learner = Learner(cfg, OBS_MEAN, OBS_STD)
    first = next(learner.target_critic.parameters()).clone()
    for i in range(1, 4):
        learner.update(rep.sample(cfg.sequences_per_batch))
        tgt, online = next(learner.target_critic.parameters()), next(learner.critic.parameters())
        if i < 3:
            assert torch.equal(tgt, first)
        else:
            assert torch.equal(tgt, online)


def test_polyak_targets_move_by_tau(small_config):
    cfg = replace(small_config, target_update="polyak", target_tau=0.25)
    rep = filled_replay(window=cfg.retrace_steps)
    learner = Learner(cfg, OBS_MEAN, OBS_STD)
    before = next(learner.target_actor.parameters()).clone()
    learner.update(rep.sample(cfg.sequences_per_batch))
    online = next(learner.actor.parameters())
    torch.testing.assert_close(
        next(learner.target_actor.parameters()), 0.75 * before + 0.25 * online
    )


def test_same_seed_same_updates_different_seed_differs(small_config):
    rep = filled_replay(window=small_config.retrace_steps)
    batch = rep.sample(small_config.sequences_per_batch)
    a = Learner(small_config, OBS_MEAN, OBS_STD, seed=5).update(batch)
    b = Learner(small_config, OBS_MEAN, OBS_STD, seed=5).update(batch)
    c = Learner(small_config, OBS_MEAN, OBS_STD, seed=6).update(batch)
    assert a == b and a != c


def test_policy_loss_ignores_padded_and_terminal_states(small_config):
    """Changing padded states, or terminal states (no action is taken there and their value
    is multiplied by gamma_t = 0), must not change any loss."""
    rep = filled_replay(window=small_config.retrace_steps, steps=8)
    batch = rep.sample(4 * small_config.sequences_per_batch)
    pad = batch.state_valid == 0
    term = np.zeros_like(pad)
    term[:, 1:] = batch.terminal > 0
    assert pad.any() and term.any()
    obs = batch.obs.copy()
    obs[pad | term] += np.array([3.0, 1.0, -1.0, 0.0], dtype=np.float32)
    a = Learner(small_config, OBS_MEAN, OBS_STD, seed=7).update(batch)
    b = Learner(small_config, OBS_MEAN, OBS_STD, seed=7).update(replace(batch, obs=obs))
    for key in ("losses/critic", "losses/policy", "mpo/kl_mean", "mpo/kl_q_rel"):
        assert a[key] == pytest.approx(b[key], rel=1e-5, abs=1e-7), key


def test_gear_exploration_mixes_uniform_over_allowed_commands_and_logs_the_mixture(small_config):
    from training import losses

    learner = Learner(small_config, OBS_MEAN, OBS_STD, seed=0)
    n = 4000
    obs = np.tile(OBS_MEAN.astype(np.float32), (n, 1))
    mask = np.ones((n, 3), np.float32)
    mask[n // 2 :, 0] = 0.0  # second half: downshift not allowed
    with torch.no_grad():
        out = learner.actor(torch.as_tensor(obs), torch.as_tensor(mask))
        p = torch.softmax(out.gear_logits, dim=-1).numpy()
    eps = 0.3
    act = learner.act(obs, mask, deterministic=False, gear_explore=eps)
    # the logged log mu is the mixture's probability of the command taken
    for rows, n_allowed in ((slice(0, n // 2), 3), (slice(n // 2, n), 2)):
        g = act.gear_cmd[rows]
        want = (1 - eps) * p[rows][np.arange(g.size), g] + eps / n_allowed
        np.testing.assert_allclose(np.exp(act.log_mu_d[rows]), want, rtol=1e-5)
    assert (act.gear_cmd[n // 2 :] != 0).all()  # never a masked command
    # frequencies follow the mixture, not the policy alone
    freq = np.bincount(act.gear_cmd[: n // 2], minlength=3) / (n // 2)
    mix = (1 - eps) * p[: n // 2].mean(axis=0) + eps / 3
    np.testing.assert_allclose(freq, mix, atol=0.04)
    # epsilon 0 is the policy itself; a mask with one allowed command gives it probability 1
    lp = torch.log_softmax(out.gear_logits, dim=-1)
    torch.testing.assert_close(losses.epsilon_uniform_log_probs(lp, torch.as_tensor(mask), 0.0), lp)
    one = torch.tensor([[0.0, 1.0, 0.0]]).expand(n, 3)
    lp1 = torch.log_softmax(out.gear_logits.masked_fill(one < 0.5, -math.inf), dim=-1)
    mixed = losses.epsilon_uniform_log_probs(lp1, one, eps)
    torch.testing.assert_close(mixed[:, 1], torch.zeros(n))
    torch.testing.assert_close(mixed[:, [0, 2]], lp1[:, [0, 2]])  # masked: as the actor
    with pytest.raises(ValueError, match="gear_explore"):
        learner.act(obs, mask, deterministic=False, gear_explore=1.0)
