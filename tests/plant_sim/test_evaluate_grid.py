"""``ecoshift evaluate`` grids: controllers × grade profiles × plant masses × cycles (serial)."""

from __future__ import annotations

import json
from pathlib import Path

from plant_sim.evaluate import main

REPO = Path(__file__).resolve().parents[2]


def _ramp(tmp_path: Path) -> Path:
    csv = tmp_path / "ramp.csv"
    csv.write_text("time_s,speed_mps\n0,0\n20,12\n70,12\n90,0\n95,0\n")
    return csv


def _hill(tmp_path: Path) -> Path:
    hill = tmp_path / "hill.csv"
    hill.write_text("position_m,grade_pct\n0,0\n100,5\n5000,5\n")
    return hill


def test_grid_json_lists_every_variant_and_physics_moves_the_right_way(tmp_path, capsys):
    out = tmp_path / "grid.json"
    argv = ["--controller", "baseline", "--controller", "dp", "--cycle", str(_ramp(tmp_path)),
            "--grade", "flat", "--grade", str(_hill(tmp_path)), "--mass", "9070",
            "--mass", "18000", "--json", str(out), "--traces", str(tmp_path / "tr")]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    runs = doc["runs"]
    assert [(r["controller"], r["grade"], r["mass_kg"]) for r in runs] == [
        (c, g, m) for c in ("baseline", "dp") for g in (None, "hill") for m in (9070.0, 18000.0)
    ]
    fuel = {(r["controller"], r["grade"], r["mass_kg"]): r["cycles"]["ramp"]["fuel_kg"]
            for r in runs}  # fmt: skip
    for c in ("baseline", "dp"):
        assert fuel[(c, "hill", 9070.0)] > 1.2 * fuel[(c, None, 9070.0)]
        assert fuel[(c, None, 18000.0)] > 1.2 * fuel[(c, None, 9070.0)]
    table = capsys.readouterr().out
    assert "controller: dp  grade: hill  mass: 18000 kg" in table
    assert (tmp_path / "tr" / "dp_ramp_ghill_m18000.npz").is_file()


def test_one_variant_keeps_the_plain_document(tmp_path):
    out = tmp_path / "one.json"
    assert main(["--cycle", str(_ramp(tmp_path)), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["controller"] == "baseline" and "runs" not in doc and "grade" not in doc


def test_grade_and_mass_reach_policy_file_runs(tmp_path):
    policy = str(REPO / "policies" / "rl_a.onnx")
    out = tmp_path / "p.json"
    argv = ["--controller", policy, "--cycle", str(_ramp(tmp_path)), "--grade", "flat",
            "--grade", str(_hill(tmp_path)), "--mass", "12000", "--json", str(out)]  # fmt: skip
    assert main(argv) == 0
    flat, hill = (r["cycles"]["ramp"]["fuel_kg"] for r in json.loads(out.read_text())["runs"])
    assert hill > 1.2 * flat


def test_bad_variants_fail_up_front_naming_them(tmp_path, capsys):
    ramp = str(_ramp(tmp_path))
    assert main(["--cycle", ramp, "--mass", "50"]) == 2
    assert "--mass 50" in capsys.readouterr().err
    assert main(["--cycle", ramp, "--grade", str(tmp_path / "none.csv")]) == 2
    assert "none.csv" in capsys.readouterr().err
    assert main(["--cycle", ramp, "--controller", str(tmp_path / "gone.onnx")]) == 2
    assert "gone.onnx: no such policy file" in capsys.readouterr().err
