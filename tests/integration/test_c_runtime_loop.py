"""The generated C actor in the controller process, over the bus: same loop as onnxruntime."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from closed_loop_helpers import metrics, run_plant, start_controller, write_short_cycle

RL_A = Path(__file__).parents[2] / "policies" / "rl_a.onnx"

pytestmark = pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)


@pytest.mark.slow
def test_c_runtime_drives_like_onnxruntime_over_the_bus(hub_url, tmp_path):
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    runs = {}
    for rt in ("onnxruntime", "c"):
        ctl_json = tmp_path / f"ctl_{rt}.json"
        ctl = start_controller(
            hub_url, str(RL_A), ctl_json, "--runtime", rt, "--idle-exit", "4", "--watchdog", "2"
        )
        plant = run_plant(
            hub_url, cycle, tmp_path / f"plant_{rt}.json", "--wait-for-controller", "60"
        )
        out, err = ctl.communicate(timeout=120)
        assert ctl.returncode == 0, out + err
        summary = json.loads(ctl_json.read_text())
        assert summary["runtime"] == rt
        assert "policy_refused" not in summary, summary.get("policy_refused")
        why = (summary["modes"], summary["transitions"][:10])
        assert summary["watchdog_handbacks"] >= 1  # the plant stopping at the end of the drive
        if summary["watchdog_handbacks_mid_run"]:
            # the plant stalled > 3 periods of wall time mid-drive (a machine loaded far beyond
            # its cores): the controller rightly handed back, and the runs are not comparable
            pytest.skip(f"{rt}: watchdog hand-back on an overloaded machine: {why}")
        assert summary["modes"].get("ACTIVE", 0) > 0.5 * summary["cycles"], why
        if rt == "c":
            assert "runtime C " in out and "libecoshift_policy.so" in out
        # one cycle per plant period: a lockstep start-up burst carries no trigger, so the
        # controller's clock is the plant's however the two processes' start-ups interleave
        assert summary["cycles"] == plant["bus"]["periods"], why
        runs[rt] = metrics(plant)
    for k in ("mpg", "fuel_kg", "accel_rmse", "distance_km"):
        assert runs["c"][k] == pytest.approx(runs["onnxruntime"][k], rel=1e-3), k
    assert runs["c"]["shifts"] == runs["onnxruntime"]["shifts"]


def test_library_of_another_policy_keeps_the_controller_passive(hub_url, tmp_path):
    from controller import c_export
    from controller.c_runtime import build_library

    c_export.export_c(RL_A.with_name("rl_b.onnx"), tmp_path / "b")
    lib = build_library(tmp_path / "b")
    cycle = str(write_short_cycle(tmp_path / "short.csv"))
    ctl_json = tmp_path / "ctl.json"
    ctl = start_controller(
        hub_url,
        str(RL_A),
        ctl_json,
        "--runtime",
        "c",
        "--c-lib",
        str(lib),
        "--idle-exit",
        "2",
        "--passive-on-refusal",
    )
    run_plant(hub_url, cycle, tmp_path / "plant.json", "--wait-for-controller", "60")
    out, err = ctl.communicate(timeout=120)
    assert ctl.returncode == 0, out + err
    assert "policy refused, staying PASSIVE" in err and "another policy" in err
    summary = json.loads(ctl_json.read_text())
    assert "ACTIVE" not in summary["modes"]
