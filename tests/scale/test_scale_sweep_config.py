"""Sweep plans from files and flags (pure; no Ray)."""

from __future__ import annotations

import math

import pytest

from ecoshift.scale.sweep_config import SweepConfigError, build_trials, load_file
from ecoshift.scale.sweep_report import pareto_front


def test_grid_file_and_flags_make_the_cartesian_product(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(
        '[train]\ncycles = 2\npreset = "cpu"\n[grid]\nseed = [1, 2]\n'
        'reward = ["A", "B"]\n[[trials]]\nseed = 7\ncycle = "ftp_hudds+wltc3"\n'
    )
    trials = build_trials(load_file(f), ["gear_explore=0.1"], [], str(f))
    assert len(trials) == 5
    argvs = [t.train_argv() for t in trials]
    assert all("--gear-explore" in a and "0.1" in a and "--cycles" in a for a in argvs)
    assert {(t.flags["seed"], t.flags.get("reward")) for t in trials} == {
        (1, "A"), (1, "B"), (2, "A"), (2, "B"), (7, None)
    }  # fmt: skip
    assert len({t.name for t in trials}) == 5
    # names depend on the flags only: the same plan names its trials the same way
    again = build_trials(load_file(f), ["gear_explore=0.1"], [], str(f))
    assert [t.name for t in again] == [t.name for t in trials]
    assert "seed-1" in trials[0].name and "reward-A" in trials[0].name


def test_yaml_and_flag_grid(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("train:\n  cycles: 1\ngrid:\n  seed: [3, 4]\n")
    trials = build_trials(load_file(f), [], ["reward=A,B"])
    assert len(trials) == 4
    assert trials[0].train_argv()[:2] == ["--cycles", "1"]
    switch = build_trials(None, ["no-progress-bar=true", "x=false"], [])
    assert switch[0].train_argv() == ["--no-progress-bar"]


def test_bad_sweeps_name_the_file_or_flag(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\nseed = 1\n")
    with pytest.raises(SweepConfigError, match=r"bad.toml.*seed.*list"):
        build_trials(load_file(bad), where=str(bad))
    broken = tmp_path / "broken.toml"
    broken.write_text("[grid\n")
    with pytest.raises(SweepConfigError, match=r"broken\.toml: not valid TOML"):
        load_file(broken)
    with pytest.raises(SweepConfigError, match="set by the sweep"):
        build_trials(None, ["out=/tmp/x"], [])
    with pytest.raises(SweepConfigError, match="KEY=VALUE"):
        build_trials(None, ["seed"], [])
    with pytest.raises(SweepConfigError, match="unknown sections"):
        (tmp_path / "u.toml").write_text("[tune]\n")
        load_file(tmp_path / "u.toml")


def test_pareto_front():
    pts = [(0.2, 1.0), (0.3, 2.0), (0.25, 0.5), (0.1, -1.0), (0.3, 1.5), (math.nan, 9.0)]
    # (0.25, 0.5) is beaten by (0.2, 1.0); (0.3, 1.5) by (0.3, 2.0); NaN is no point
    assert pareto_front(pts) == [3, 0, 1]
