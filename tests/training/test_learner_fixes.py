"""The learner fixes behind a stable run (docs/training.md, "Why the runs collapsed"):
choice-only cloning, gear KL over choice states, kept baseline data, cycle variants."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plant_sim.cycle_variants import (
    VariantSpec,
    augmented_mix,
    make_variant,
    micro_trips,
    variant_specs,
)
from plant_sim.cycles import load_cycle
from training import losses
from training.networks import Actor
from training.replay import SequenceReplay, Transitions, concat_batches
from training.warmstart import BaselineData, behaviour_clone


def _decision_period_data(n: int = 6000, period: int = 10, shift_rate: float = 0.13, seed: int = 0):
    """Baseline-like data at a 1-in-``period`` decision period: choices only on decision
    states, and the baseline shifts in ``shift_rate`` of those."""
    rng = np.random.default_rng(seed)
    obs = np.column_stack(
        [
            rng.uniform(0, 25, n),
            rng.normal(0, 0.5, n),
            rng.normal(0, 0.5, n),
            rng.integers(1, 11, n),
        ]
    ).astype(np.float32)
    decision = (np.arange(n) % period) == 0
    mask = np.tile(np.array([0.0, 1.0, 0.0], np.float32), (n, 1))
    mask[decision] = 1.0
    gear = np.ones(n, np.int64)
    shifts = decision & (rng.random(n) < shift_rate)
    gear[shifts] = rng.choice([0, 2], shifts.sum())
    return BaselineData(
        obs=obs,
        gear_mask=mask,
        torque_norm=np.zeros(n, np.float32),
        gear_cmd=gear,
        reward_mean=-0.04,
        transitions=0,
    )


def _clone(data: BaselineData, shift_weight: float) -> dict[str, float]:
    torch.manual_seed(0)
    actor = Actor(data.obs.mean(0), data.obs.std(0) + 1e-3, hidden_sizes=(32, 32))
    return behaviour_clone(
        actor, data, 400, std_target=0.02, lr=3e-3, batch_size=512, shift_weight=shift_weight
    )


def test_clone_shifts_at_the_baselines_rate_on_decision_states():
    """Choice-only cross-entropy: p(shift) on decision states ~ the baseline's 13 %; the old
    30x class weight pushes it far above (the 66 % the review measured)."""
    data = _decision_period_data()
    fit = _clone(data, shift_weight=1.0)
    assert fit["bc/baseline_shift_choice"] == pytest.approx(0.13, abs=0.03)
    assert 0.04 < fit["bc/p_shift_choice"] < 0.25
    heavy = _clone(data, shift_weight=30.0)
    assert heavy["bc/p_shift_choice"] > 0.5


def test_gear_kl_and_nll_average_over_states_with_a_choice_only():
    s, m = 10, 4
    g = torch.Generator().manual_seed(0)
    log_t = torch.log_softmax(torch.randn(s, 3, generator=g), -1)
    log_o = torch.log_softmax(torch.randn(s, 3, generator=g), -1)
    choice = torch.zeros(s)
    choice[3] = 1.0
    kw = dict(
        samples=torch.zeros(s, m),
        torque_weights=torch.full((s, m), 1.0 / m),
        gear_weights=log_t.exp(),
        mean_online=torch.zeros(s),
        std_online=torch.ones(s),
        log_p_gear_online=log_o,
        mean_target=torch.zeros(s),
        std_target=torch.ones(s),
        log_p_gear_target=log_t,
        alpha_mean=torch.tensor(1.0),
        alpha_std=torch.tensor(1.0),
        alpha_gear=torch.tensor(1.0),
        epsilon_mean=0.1,
        epsilon_std=0.1,
        epsilon_gear=0.1,
        state_mask=torch.ones(s),
    )
    out = losses.m_step(**kw, gear_state_mask=choice)
    kl3 = losses.categorical_kl(log_t[3:4], log_o[3:4])[0]
    torch.testing.assert_close(out.kl_gear, kl3)
    torch.testing.assert_close(out.nll_gear, -(log_t[3].exp() * log_o[3]).sum())
    everywhere = losses.m_step(**kw)  # the old normalisation: all states
    torch.testing.assert_close(everywhere.kl_gear, losses.categorical_kl(log_t, log_o).mean())


def _fill(replay: SequenceReplay, steps: int, reward: float) -> None:
    n = replay.num_streams
    obs = np.zeros((n, 4), np.float32)
    for _ in range(steps):
        replay.add(
            Transitions(
                obs=obs,
                gear_mask=np.ones((n, 3), np.float32),
                torque_norm=np.zeros(n, np.float32),
                gear_cmd=np.ones(n, np.int64),
                reward=np.full(n, reward, np.float32),
                terminal=np.zeros(n, bool),
                truncated=np.zeros(n, bool),
                log_mu_c=np.zeros(n, np.float32),
                log_mu_d=np.zeros(n, np.float32),
                next_obs=obs,
                next_gear_mask=np.ones((n, 3), np.float32),
            )
        )


def test_concat_batches_keeps_windows_in_order():
    a, b = SequenceReplay(2, 100, 4, seed=0), SequenceReplay(2, 100, 4, seed=1)
    _fill(a, 20, -1.0)
    _fill(b, 20, -2.0)
    both = concat_batches(a.sample(3), b.sample(5))
    assert both.reward.shape == (8, 4) and both.obs.shape == (8, 5, 4)
    real = both.valid > 0  # padded transitions carry reward 0
    assert np.all(both.reward[:3][real[:3]] == -1.0) and np.all(both.reward[3:][real[3:]] == -2.0)
    assert real[:3].any() and real[3:].any()


def test_micro_trips_cut_at_stops_and_cover_the_trace():
    cyc = load_cycle("udds")
    trips = micro_trips(cyc)
    assert len(trips) > 5
    assert sum(len(v) for _, v in trips) == len(cyc.speed_mps) + len(trips) - 1  # shared stops
    for t, _v in trips:
        assert t[0] == 0.0 and np.all(np.diff(t) > 0)


def test_variants_are_seeded_scaled_and_keep_the_base_first():
    cyc = load_cycle("udds")
    spec = VariantSpec(shuffle_seed=5, speed_scale=0.8, time_scale=1.25)
    var = make_variant(cyc, spec)
    assert var.max_speed_mps == pytest.approx(0.8 * cyc.max_speed_mps)
    assert var.distance_m == pytest.approx(0.8 * 1.25 * cyc.distance_m, rel=1e-4)
    assert np.all(np.diff(var.time_s) > 0)
    assert variant_specs(3, 7) == variant_specs(3, 7) != variant_specs(3, 8)
    mix = augmented_mix(cyc, 2, seed=7)
    assert mix.name == "udds+aug2@7"
    assert np.array_equal(mix.speed_mps[: len(cyc.speed_mps)], cyc.speed_mps)
    assert augmented_mix(cyc, 0, seed=7) is cyc


def test_seed_curves_overlay_writes_a_png_and_the_spread(tmp_path):
    from training.curves import CSV_COLUMNS, append_row, plot_seed_curves

    runs = {}
    for seed, gains in ((1, [-1.0, 0.5, 0.4]), (2, [-1.0, 0.2, 0.3])):
        d = tmp_path / f"s{seed}"
        d.mkdir()
        for i, g in enumerate(gains):
            row = {c: 0.0 for c in CSV_COLUMNS}
            row.update(
                learner_updates=500 * i, eval_mpg_gain_pct=g, eval_shifts=300, is_best=int(i == 1)
            )
            append_row(d / "curves.csv", row)
        runs[f"seed {seed}"] = d
    png = tmp_path / "seeds.png"
    summary = plot_seed_curves(runs, png, "test", baseline_shifts=445)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["seed 1"]["final_gain_pct"] == 0.4
    assert summary["seed 1"]["best_gain_pct"] == 0.5 and summary["seed 1"]["best_updates"] == 500
    with pytest.raises(FileNotFoundError, match="nope"):
        plot_seed_curves({"x": tmp_path / "nope"}, png)
