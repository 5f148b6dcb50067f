"""Presets and config validation."""

from __future__ import annotations

import dataclasses

import pytest

from training.config import PRESETS, LearnerConfig, ReplayConfig, TrainPreset, get_preset


def test_paper_preset_is_table_1():
    cfg = get_preset("paper").learner
    table_1 = {
        "actor_lr": 1e-5,
        "critic_lr": 1e-4,
        "epsilon_eta": 0.1,  # "dual constraint"
        "epsilon_mean": 0.1,
        "epsilon_std": 0.001,
        "epsilon_gear": 0.1,
        "alpha_init": 10.0,
        "retrace_steps": 15,
        "num_action_samples": 40,
        "discount": 0.99,
        "retrace_lambda": 0.9,
        "hidden_sizes": (256, 256, 256),
    }
    for name, value in table_1.items():
        assert getattr(cfg, name) == value, name
    assert cfg.states_per_batch == 3072  # "batch size 3072" = states per update
    assert cfg.sequences_per_batch * (cfg.retrace_steps + 1) == 3072


def test_cpu_preset_keeps_the_algorithm_and_shrinks_the_batch():
    paper, cpu = get_preset("paper").learner, get_preset("cpu").learner
    for name in ("epsilon_std", "alpha_init",
                 "retrace_steps", "discount", "retrace_lambda", "hidden_sizes"):  # fmt: skip
        assert getattr(cpu, name) == getattr(paper, name), name
    # the KL bounds are tightened (docs/training.md): the torque mean 10x more than the gear
    assert cpu.epsilon_eta < paper.epsilon_eta and cpu.epsilon_gear < paper.epsilon_gear
    assert cpu.epsilon_mean < cpu.epsilon_gear
    assert cpu.states_per_batch < paper.states_per_batch
    assert "windows" in cpu.batch_layout()


def test_unknown_preset_lists_known_ones():
    with pytest.raises(ValueError, match=r"\['cpu', 'paper', 'smoke'\]"):
        get_preset("gpu")


@pytest.mark.parametrize(
    "field, value",
    [
        ("actor_lr", 0.0),
        ("critic_lr", float("nan")),
        ("dual_lr", -1.0),
        ("epsilon_std", 0.0),
        ("alpha_init", 1e-6),
        ("eta_init", 0.0),
        ("retrace_steps", 0),
        ("num_action_samples", 2.5),
        ("discount", 1.0),
        ("retrace_lambda", 1.5),
        ("target_update", "soft"),
        ("target_tau", 0.0),
        ("grad_clip_norm", -1.0),
        ("hidden_sizes", ()),
        ("std_min", 1.0),
    ],
)
def test_bad_values_are_named(field, value):
    with pytest.raises(ValueError, match=rf"LearnerConfig\.{field}="):
        LearnerConfig(**{field: value})


def test_replay_and_preset_validation():
    with pytest.raises(ValueError, match="min_transitions_to_learn"):
        ReplayConfig(capacity_transitions=10, min_transitions_to_learn=11)
    with pytest.raises(ValueError, match="max_learner_updates"):
        TrainPreset(name="x", max_learner_updates=0)


def test_config_dict_roundtrip_and_unknown_keys():
    for preset in PRESETS.values():
        cfg = preset.learner
        assert LearnerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="bogus"):
        LearnerConfig.from_dict({"bogus": 1})


def test_every_field_has_a_docstring():
    import inspect

    import training.config as mod

    src = inspect.getsource(mod)
    for cls in (LearnerConfig, ReplayConfig, TrainPreset):
        for f in dataclasses.fields(cls):
            block = src.split(f"    {f.name}:", 1)[1].split("\n", 2)
            assert block[1].strip().startswith('"""'), f"{cls.__name__}.{f.name} lacks a docstring"


def test_loop_flags_reach_the_loop_config_and_bad_values_are_named():
    from training.train import TrainLoopConfig, _loop_config, build_parser

    args = build_parser().parse_args(
        ["--out", "x", "--gear-explore", "0.05", "--gear-decision-steps", "10"]
    )
    loop = _loop_config(args)
    assert loop.gear_explore == 0.05 and loop.gear_decision_steps == 10
    assert TrainLoopConfig().gear_explore == 0.0  # the paper samples pi itself
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="gear_explore"):
            TrainLoopConfig(gear_explore=bad)
