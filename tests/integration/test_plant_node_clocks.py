"""Lockstep and real time give the same trajectory for the same commands (docs/closed_loop.md).

A scripted controller process answers every trigger k with fixed commands (plant_sim.
scripted_controller ``pattern``: torque control, torque limit, XBR braking, shift requests) and
repeats them at the DBC rates between triggers. The plant runs the same short cycle once in
lockstep and once on the wall clock; the per-period trajectories must be identical.

Real time on a shared 2-core machine can miss a deadline (a controller descheduled for more than
TSC1's 30 ms timeout, a plant tick half a period late). Such a period is recorded in the trace
(``fresh_commands``, ``max_lateness_s``); everything before it must still agree exactly, and
the run is repeated up to four times to get one that holds every deadline.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "plant_sim"))
from can_node_helpers import finish, run_node, start_scripted, write_cycle

ATTEMPTS = 4
COMPARED = (
    "speed_mps",
    "position_m",
    "accel_mps2",
    "gear",
    "engine_speed_rpm",
    "engine_request_nm",
    "brake_torque_nm",
    "fuel_rate_gps",
    "shift_overridden",
)


def _run(url: str, cycle: Path, tmp: Path, tag: str, *extra: str) -> tuple[dict, dict]:
    ctl = start_scripted(url, "--script", "pattern", "--repeat", "--idle-exit", "1")
    trace = tmp / f"{tag}.npz"
    rc, doc = run_node(
        url, cycle, tmp / f"{tag}.json", "--wait-for-controller", "20", "--trace", str(trace),
        *extra,
    )  # fmt: skip
    finish(ctl)
    assert rc == 0
    assert doc["bus"]["startup_bursts"] == 1  # the controller saw the same triggers
    return doc, dict(np.load(trace))


def test_same_commands_give_the_same_trajectory_in_lockstep_and_real_time(hub_url, tmp_path):
    cycle = write_cycle(tmp_path / "c.csv", [(0, 0), (2, 3), (3, 3.5)])
    lock_doc, lock = _run(hub_url, cycle, tmp_path, "lockstep")
    n = lock_doc["bus"]["periods"]
    assert n == 30 and lock_doc["bus"]["fallback_periods"] == 0
    assert lock["torque_overridden"].sum() > 20 and lock["brake_overridden"].sum() > 0
    assert lock["gear_requested"].sum() > 0 and lock["shift_overridden"].sum() > 0
    clean_runs = []
    for attempt in range(ATTEMPTS):
        doc, rt = _run(hub_url, cycle, tmp_path, f"realtime{attempt}", "--realtime")
        assert doc["bus"]["clock"] == "realtime" and doc["bus"]["periods"] == n
        # first period whose commands were not all fresh, or whose tick was half a period late
        bad = (rt["fresh_commands"] != lock["fresh_commands"]) | (rt["max_lateness_s"] > 0.05)
        clean = int(np.argmax(bad)) if bad.any() else n
        for name in COMPARED:
            np.testing.assert_array_equal(
                rt[name][:clean], lock[name][:clean], err_msg=f"{name}, attempt {attempt}"
            )
        if clean == n:
            clean_runs.append(attempt)
            break
        late_ms = doc["bus"]["max_lateness_s"] * 1000
        print(
            f"attempt {attempt}: deadline missed at period {clean} (max lateness {late_ms:.0f} ms)"
        )
    if not clean_runs:
        pytest.skip(f"this machine could not hold real-time deadlines in {ATTEMPTS} attempts")
    for name in COMPARED:
        np.testing.assert_array_equal(rt[name], lock[name], err_msg=name)
