"""A policy's gear decision period: shifts only on every k-th control step, in the env and on
the controller's chain alike (the policy file's ``gear_decision_steps`` metadata)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from controller.pipeline import ControlPipeline
from controller.policy import OnnxPolicy, PolicyError
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.env import VecPlantEnv
from plant_sim.pipeline_eval import run_pipeline

sys.path.insert(0, str(Path(__file__).parents[1] / "controller"))
from policy_factory import write_policy


def _shift_steps_env(k: int) -> list[int]:
    env = VecPlantEnv(1, "hudds", gear_decision_steps=k)
    _obs, info = env.reset(seed=0)
    steps = []
    for _ in range(1200):
        up = info["gear_mask"][:, 2].astype(np.int64)  # upshift whenever allowed
        step = int(env.state["step"][0])
        _obs, _r, _t, _tr, info = env.step((np.full(1, 6000.0), up))
        if up[0]:
            steps.append(step)
    return steps


def test_env_masks_shifts_between_decision_steps():
    every = _shift_steps_env(1)
    assert any(s % 10 for s in every)  # without a period, shifts land anywhere
    periodic = _shift_steps_env(10)
    assert len(periodic) >= 3 and all(s % 10 == 0 for s in periodic)


def _short(seconds: float = 200.0) -> Cycle:
    full = load_cycle("hudds")
    keep = full.time_s <= seconds
    return Cycle("hudds_200s", full.time_s[keep], full.speed_mps[keep], source="slice of hudds")


def _shift_cycles_pipeline(tmp_path: Path, k: int) -> list[int]:
    path = write_policy(
        tmp_path / f"p{k}.onnx", seed=2, hold_bias=-2.0, metadata={"gear_decision_steps": k}
    )
    pipe = ControlPipeline.for_policy_file(path)
    assert pipe.gear_decision_steps == k
    gear = run_pipeline(pipe, _short()).trace["selected_gear"]
    # trace row i is the plant after applying cycle i's command
    return [i for i in range(1, len(gear)) if gear[i] != gear[i - 1]]


def test_controller_chain_shifts_only_on_decision_cycles(tmp_path):
    every = _shift_cycles_pipeline(tmp_path, 1)
    assert len(every) >= 3 and any(c % 7 for c in every)
    periodic = _shift_cycles_pipeline(tmp_path, 7)
    assert len(periodic) >= 3 and all(c % 7 == 0 for c in periodic)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "10"])
def test_a_bad_decision_period_refuses_the_file(tmp_path, bad):
    path = write_policy(tmp_path / "bad.onnx", metadata={"gear_decision_steps": bad})
    with pytest.raises(PolicyError, match="gear_decision_steps"):
        OnnxPolicy(path)


def test_files_without_the_key_decide_every_cycle(tmp_path):
    assert OnnxPolicy(write_policy(tmp_path / "old.onnx")).gear_decision_steps == 1
