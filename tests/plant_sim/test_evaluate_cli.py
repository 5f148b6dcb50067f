"""``ecoshift evaluate`` in process: JSON shape, table, and errors naming file and line."""

from __future__ import annotations

import json

import pytest

from plant_sim.evaluate import main
from plant_sim.metrics import JSON_KEYS


def test_baseline_json_and_table(tmp_path, capsys):
    out = tmp_path / "out.json"
    csv = tmp_path / "ramp.csv"
    csv.write_text("time_s,speed_mps\n0,0\n20,10\n60,10\n80,0\n90,0\n")
    assert main(["--controller", "baseline", "--cycle", "nycc", "--cycle", str(csv),
                 "--json", str(out)]) == 0  # fmt: skip
    doc = json.loads(out.read_text())
    assert doc["controller"] == "baseline" and doc["control_period_s"] == 0.1
    assert list(doc["cycles"]) == ["nycc", "ramp"]
    for entry in doc["cycles"].values():
        assert set(JSON_KEYS) <= set(entry)
        assert entry["collisions"] == 0
    assert doc["cycles"]["ramp"]["duration_s"] == pytest.approx(90.0)
    assert doc["cycles"]["nycc"]["operating_points"]["bsfc_g_per_kwh"] > 190
    table = capsys.readouterr().out
    assert "nycc" in table and "ramp" in table and "MPG" in table


def test_dp_controller_and_traces(tmp_path):
    out = tmp_path / "dp.json"
    assert main(["--controller", "dp", "--cycle", "nycc", "--json", str(out),
                 "--traces", str(tmp_path)]) == 0  # fmt: skip
    entry = json.loads(out.read_text())["cycles"]["nycc"]
    assert entry["dp_planned_shifts"] > 0 and entry["collisions"] == 0
    assert (tmp_path / "dp_nycc.npz").is_file()


def test_errors_name_the_file_and_line(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_mps\n0,0\n1,fast\n")
    assert main(["--cycle", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "line 3" in err
    assert main(["--controller", "magic", "--cycle", "nycc"]) == 2
    assert "unknown controller 'magic'" in capsys.readouterr().err
    assert main(["--cycle", "nowhere"]) == 2
    assert "unknown cycle 'nowhere'" in capsys.readouterr().err


def test_policy_files_plug_in_through_the_loader_table(tmp_path, monkeypatch):
    from controller.baseline import BaselineController
    from plant_sim import rollout

    seen = []

    def load(path, params):
        seen.append(path.name)
        policy = BaselineController(spec=params.vehicle)
        policy.name = path.name
        return policy

    monkeypatch.setitem(rollout.POLICY_FILE_LOADERS, ".pol", load)
    policy_file = tmp_path / "mine.pol"
    policy_file.write_bytes(b"x")
    out = tmp_path / "p.json"
    assert main(["--controller", str(policy_file), "--cycle", "nycc", "--json", str(out)]) == 0
    assert seen == ["mine.pol"]
    assert json.loads(out.read_text())["cycles"]["nycc"]["collisions"] == 0
    assert main(["--controller", str(tmp_path / "missing.pol"), "--cycle", "nycc"]) == 2
    lazy = "controller.baseline:BaselineController"
    assert rollout._resolve_loader(lazy) is BaselineController
