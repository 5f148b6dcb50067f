"""The controller's decision chain (policy → actuation → supervisor) driving the simulated truck."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from controller import supervisor as sv
from controller.pipeline import BaselinePolicy, ControlPipeline, paper_limits
from plant_sim.cycles import Cycle, load_cycle
from plant_sim.pipeline_eval import readings_from_outputs, run_pipeline

sys.path.insert(0, str(Path(__file__).parents[1] / "controller"))
from policy_factory import write_policy


def _short_cycle(seconds: int = 120) -> Cycle:
    full = load_cycle("hudds")
    keep = full.time_s <= seconds
    return Cycle("hudds_120s", full.time_s[keep], full.speed_mps[keep], source="slice of hudds")


def test_baseline_through_the_supervisor_matches_the_in_process_baseline():
    from plant_sim.evaluate import evaluate
    from plant_sim.params import PlantParams

    (res,) = evaluate("baseline", ["hudds"], PlantParams())
    ref = {k: getattr(res.metrics, k) for k in ("mpg", "accel_rmse", "shifts")}
    pipe = ControlPipeline(BaselinePolicy(), limits=paper_limits())
    run = run_pipeline(pipe, "hudds")
    m = run.metrics
    assert run.modes.get("ACTIVE", 0) > 0.99 * sum(run.modes.values())
    assert m.collisions == 0
    assert m.mpg == pytest.approx(ref["mpg"], rel=0.01)
    assert m.accel_rmse == pytest.approx(ref["accel_rmse"], rel=0.02)
    assert abs(m.shifts - ref["shifts"]) <= max(1, 0.01 * ref["shifts"])


def test_onnx_policy_drives_inside_the_envelope(tmp_path):
    policy = write_policy(tmp_path / "tiny.onnx", hold_bias=3.0)
    pipe = ControlPipeline.for_policy_file(policy)
    cyc = _short_cycle()
    from plant_sim.pipeline_eval import actuator_command
    from plant_sim.vehicle import SingleVehiclePlant

    plant = SingleVehiclePlant(cyc)
    out = plant.reset()
    active = 0
    while not plant.done:
        r = readings_from_outputs(out)
        res = pipe.cycle(r)
        inputs = pipe.supervisor_inputs(r)
        assert sv.command_in_envelope(res.command, inputs, pipe.limits), sv.envelope_violations(
            res.command, inputs, pipe.limits
        )
        active += res.command.mode is sv.Mode.ACTIVE
        out = plant.step(actuator_command(res.command, out.nominal_friction_torque_nm))
    assert active > 0.9 * len(cyc.time_s) * 10 * 0.9
    assert np.isfinite(plant.metrics().fuel_kg)
