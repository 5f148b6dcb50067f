"""Plant and controller as separate processes over a hub: agreement, faults, logs, replay."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from closed_loop_helpers import (
    cli,
    metrics,
    run_plant,
    start_controller,
    write_short_cycle,
)

from plant_sim.evaluate import evaluate
from plant_sim.params import PlantParams

sys.path.insert(0, str(Path(__file__).parents[1] / "controller"))

KEYS = ("mpg", "fuel_kg", "accel_rmse", "distance_km")


def _in_process_baseline(cycle: str) -> dict:
    (res,) = evaluate("baseline", [cycle], PlantParams())
    m = res.metrics
    return {k: getattr(m, k) for k in (*KEYS, "shifts", "collisions")}


@pytest.mark.slow
def test_hudds_baseline_over_the_bus_matches_in_process_within_1pct(hub_url, tmp_path):
    ctl = start_controller(hub_url, "baseline", tmp_path / "ctl.json", "--watchdog", "2")
    plant = run_plant(hub_url, "hudds", tmp_path / "plant.json", "--wait-for-controller", "30")
    bus = metrics(plant)
    out, err = ctl.communicate(timeout=60)
    assert ctl.returncode == 0, out + err
    ref = _in_process_baseline("hudds")
    for k in KEYS:
        assert bus[k] == pytest.approx(ref[k], rel=0.01), k
    assert abs(bus["shifts"] - ref["shifts"]) <= max(1, round(0.01 * ref["shifts"]))
    assert bus["collisions"] == 0
    summary = json.loads((tmp_path / "ctl.json").read_text())
    why = (summary["modes"], summary["transitions"][:20], plant["bus"]["controller_timeouts"])
    assert summary["modes"]["ACTIVE"] > 0.99 * summary["cycles"], why
    assert sum(summary["latency_us"]["histogram"].values()) == summary["cycles"]


def test_demo_main_command_runs_the_shipped_policy_over_the_bus(tmp_path):
    """The README's main command, on a short cycle: hub, plant and controller processes, run
    from a directory without policies/ (the shipped policy is found wherever demo runs)."""
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    r = subprocess.run(
        cli("demo", "--cycle", cycle, "--json", "demo.json"),
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "rl_a over the bus" in r.stdout and "baseline (in process)" in r.stdout
    # no path of a file demo has already deleted (its nodes' summaries go through a temp dir)
    for line in r.stdout.splitlines():
        if line.startswith("wrote "):
            for name in line[len("wrote ") :].split(", "):
                assert (tmp_path / name).exists(), line
    doc = json.loads((tmp_path / "demo.json").read_text())
    assert doc["controller"]["modes"].get("ACTIVE", 0) > 0.9 * doc["controller"]["cycles"]
    bus = metrics(doc["plant"])
    assert bus["collisions"] == 0
    # the same policy file evaluated in process (ecoshift evaluate) agrees within 1 %
    policy = str(Path(__file__).parents[2] / "policies" / "rl_a.onnx")
    (res,) = evaluate(policy, [cycle], PlantParams())
    for k in KEYS:
        assert bus[k] == pytest.approx(getattr(res.metrics, k), rel=0.01), k
    assert abs(bus["shifts"] - res.metrics.shifts) <= 1
