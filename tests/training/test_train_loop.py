"""End-to-end tests of ``ecoshift train`` on a 60-s slice of ftp_hudds (seconds, not minutes).

Real simulator, real learner, real export and onnxruntime; the run is tiny (4 trucks, a few
dozen learner updates) so that it checks the plumbing, not the learning.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from train_helpers import tiny_args, write_slice

from controller.policy import OnnxPolicy
from training.checkpoint import load_checkpoint
from training.curves import CSV_COLUMNS, read_rows
from training.train import main, score

EXPORT_RUN_KEYS = (
    "torque_scale_nm",
    "control_period_s",
    "dbc_sha256",
    "gear_ratios",
    "final_drive",
    "reward_weights",
    "reward_set",
    "command",
    "git_commit",
    "wall_time_s",
    "preset",
    "training_cycles",
    "training_cycle_names",
)


@pytest.fixture(scope="module")
def slice_csv(tmp_path_factory) -> Path:
    return write_slice(tmp_path_factory.mktemp("cycle") / "ftp_slice60.csv")


@pytest.fixture(scope="module")
def exported_run(tmp_path_factory, slice_csv) -> tuple[Path, Path]:
    """One training cycle with export: (run dir, policy path)."""
    root = tmp_path_factory.mktemp("run")
    out, policy = root / "run", root / "policies" / "tiny.onnx"
    assert main(tiny_args(slice_csv, out, 1, "--export", str(policy))) == 0
    return out, policy


def test_smoke_run_writes_checkpoints_log_and_plot(exported_run):
    out, _ = exported_run
    for name in ("last.pt", "best.pt", "curves.csv", "curves.png", "train.log"):
        assert (out / name).is_file(), name
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    payload = load_checkpoint(out / "last.pt")
    assert payload["replay"] is not None
    assert payload["learner"]["num_updates"] > 0
    run = payload["run"]
    for key in EXPORT_RUN_KEYS:
        assert key in run, key
    assert run["training_cycles"] == 1
    assert run["training_cycle_names"] == ["ftp_slice60"]
    assert run["reward_set"] == "A" and run["seed"] == 3
    assert run["command"].startswith("ecoshift train ")
    assert len(run["dbc_sha256"]) == 64 and len(run["gear_ratios"]) == 10


def test_curves_csv_has_the_columns_and_one_row_per_cycle(exported_run):
    out, _ = exported_run
    header = (out / "curves.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == CSV_COLUMNS
    rows = read_rows(out / "curves.csv")
    assert [r["cycle"] for r in rows] == [0.0, 1.0]
    assert rows[0]["learner_updates"] == 0 and rows[1]["learner_updates"] > 0
    assert rows[1]["env_steps"] == 600  # one 60-s cycle at 0.1 s
    for r in rows:
        assert math.isfinite(r["eval_mpg"]) and r["eval_mpg"] > 0
        assert r["eval_accel_rmse"] >= 0
    assert math.isfinite(rows[1]["critic_loss"])
    assert sum(r["is_best"] for r in rows) >= 1


def test_export_loads_in_the_controller_runtime(exported_run):
    out, policy = exported_run
    pol = OnnxPolicy(policy)
    prov = pol.metadata["provenance"]
    assert prov["command"].startswith("ecoshift train ") and "--export" in prov["command"]
    assert prov["seed"] == 3 and prov["preset"] == "smoke"
    assert prov["training_cycle_names"] == ["ftp_slice60"]
    assert prov["wall_time_s"] > 0
    best = load_checkpoint(out / "best.pt")
    assert prov["training_cycles"] == best["run"]["training_cycles"]
    torque, gear = pol.act(np.array([[5.0, 0.2, 0.5, 3.0]]), np.array([[1, 1, 1]], bool))
    assert np.isfinite(torque).all() and gear[0] in (-1, 0, 1)


@pytest.mark.parametrize("extra", [(), ("--eval-every-updates", "4")], ids=["ends", "probes"])
def test_resume_continues_identically(tmp_path, slice_csv, extra):
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert main(tiny_args(slice_csv, straight, 2, *extra)) == 0
    assert main(tiny_args(slice_csv, split, 1, *extra)) == 0
    assert main(tiny_args(slice_csv, split, 2, "--resume", *extra)) == 0
    a, b = read_rows(straight / "curves.csv"), read_rows(split / "curves.csv")
    assert len(a) == len(b) == (3 if not extra else len(a)) >= 3
    for ra, rb in zip(a, b):
        for col in CSV_COLUMNS:
            if col != "wall_time_s":
                assert ra[col] == rb[col] or (math.isnan(ra[col]) and math.isnan(rb[col])), col
    la = load_checkpoint(straight / "last.pt")["learner"]
    lb = load_checkpoint(split / "last.pt")["learner"]
    assert la["num_updates"] == lb["num_updates"] > 0
    for part in ("actor", "critic"):
        for k, v in la[part].items():
            assert torch.equal(v, lb[part][k]), (part, k)


def test_resume_refuses_a_different_reward_set(tmp_path, slice_csv, capsys):
    out = tmp_path / "r"
    assert main(tiny_args(slice_csv, out, 0)) == 0
    args = tiny_args(slice_csv, out, 1, "--resume")
    args[args.index("--reward") + 1] = "B"
    assert main(args) == 2
    assert "reward_set='A'" in capsys.readouterr().err


def test_resume_without_checkpoint_is_an_error(tmp_path, slice_csv, capsys):
    assert main(tiny_args(slice_csv, tmp_path / "none", 1, "--resume")) == 2
    assert "last.pt does not exist" in capsys.readouterr().err


def test_score_requires_rmse_bound_and_no_collision():
    assert score(12.0, 0.35, 0, 0.40) == 12.0
    assert score(12.0, 0.41, 0, 0.40) == -math.inf
    assert score(12.0, 0.30, 1, 0.40) == -math.inf
    assert score(-3.0, 0.20, 0, 0.40) == -3.0
    assert score(float("nan"), 0.20, 0, 0.40) == -math.inf


def test_probes_inside_a_cycle_log_rows_and_leave_training_unchanged(tmp_path, slice_csv):
    plain, probed = tmp_path / "plain", tmp_path / "probed"
    assert main(tiny_args(slice_csv, plain, 1)) == 0
    assert main(tiny_args(slice_csv, probed, 1, "--eval-every-updates", "4")) == 0
    a, b = read_rows(plain / "curves.csv"), read_rows(probed / "curves.csv")
    cycles = [r["cycle"] for r in b]
    probes = [c for c in cycles if c not in (0.0, 1.0)]
    assert [r["cycle"] for r in a] == [0.0, 1.0] and len(probes) >= 2
    assert cycles == sorted(cycles) and all(0.0 < c < 1.0 for c in probes)
    assert all(r["learner_updates"] % 4 == 0 for r in b if r["cycle"] in probes)
    # the cycle-end rows and the final weights are those of the run without probes
    ends = [r for r in b if r["cycle"] in (0.0, 1.0)]
    for ra, rb in zip(a, ends):
        assert ra["eval_mpg"] == rb["eval_mpg"] and ra["learner_updates"] == rb["learner_updates"]
    la = load_checkpoint(plain / "last.pt")["learner"]
    lb = load_checkpoint(probed / "last.pt")["learner"]
    for part in ("actor", "critic"):
        for k, v in la[part].items():
            assert torch.equal(v, lb[part][k]), (part, k)
    # best.pt is the best-scoring row, probes included
    best_row = max(b, key=lambda r: (r["eval_score"], -r["cycle"]))
    best = load_checkpoint(probed / "best.pt")
    assert best["run"]["best_cycle"] == pytest.approx(best_row["cycle"])
    assert best["learner"]["num_updates"] == best["run"]["best_updates"]


def test_a_non_empty_out_is_refused_unless_resume_or_overwrite(tmp_path, slice_csv, capsys):
    """Starting a fresh run over an old one would delete its checkpoints before the new run has
    any: refused, and nothing in the directory is touched."""
    out = tmp_path / "old_run"
    out.mkdir()
    (out / "best.pt").write_bytes(b"the user's old checkpoint")
    (out / "notes.txt").write_text("mine")
    assert main(tiny_args(slice_csv, out, 0)) == 2
    err = capsys.readouterr().err
    assert "is not empty (best.pt, notes.txt)" in err and "--overwrite" in err
    assert (out / "best.pt").read_bytes() == b"the user's old checkpoint"
    assert main(tiny_args(slice_csv, out, 0, "--resume", "--overwrite")) == 2
    assert "pick one" in capsys.readouterr().err
    assert main(tiny_args(slice_csv, out, 0, "--overwrite")) == 0
    assert (out / "notes.txt").read_text() == "mine"  # --overwrite replaces only run files
    assert load_checkpoint(out / "best.pt")["run"]["training_cycles"] == 0


def test_progress_lines_come_before_the_warm_start_work(tmp_path, slice_csv, capsys):
    """The first minute of a run (baseline evaluation, warm start) prints what it is doing."""
    args = [a for a in tiny_args(slice_csv, tmp_path / "r", 0) if a != "--no-progress"]
    assert main(args) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert lines[0].startswith(f"train {tmp_path / 'r'}: preset smoke") and "warm start" in lines[0]
    assert lines[1].startswith("baseline on ftp_slice60: MPG ")
    assert "4 trucks x 600 steps" in lines[1]
    assert lines[2].startswith("warm start: 2400 baseline transitions")


def test_best_summary_explains_a_kept_cycle_0_instead_of_score_inf():
    from training.train import best_summary

    ev = {"mpg": 6.4, "mpg_gain_pct": -10.8, "accel_rmse": 0.47, "shifts": 9, "collisions": 0}
    line = best_summary({"best_cycle": 0, "best_score": -math.inf, "best_eval": ev}, 0.40)
    assert "inf" not in line
    assert line.startswith("best cycle 0: MPG 6.400 (-10.80 %), RMSE 0.470, 0 collisions")
    assert "no cycle met the bounds (RMSE <= 0.4 m/s², 0 collisions)" in line
    good = best_summary({"best_cycle": 2, "best_score": 1.5, "best_eval": ev}, 0.40)
    assert good.endswith("score +1.50 % MPG")


@pytest.mark.slow
def test_smoke_preset_trains_and_exports_a_tiny_policy_end_to_end(tmp_path):
    """`ecoshift train --smoke`, the README's first-hour step: the whole CLI process, warm
    start to a policy file the controller accepts (timing: see the README, not asserted)."""
    import subprocess
    import sys

    out = tmp_path / "smoke"
    r = subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "train", "--smoke", "--out", str(out),
         "--export", str(out / "smoke.onnx"), "--no-progress"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    pol = OnnxPolicy(out / "smoke.onnx")
    assert pol.metadata["provenance"]["preset"] == "smoke"
    run = load_checkpoint(out / "last.pt")["run"]
    assert run["training_cycles"] == 1 and run["training_cycle_names"] == ["nycc"]
    assert run["learner_config"]["hidden_sizes"] == [32, 32]


def test_a_cycle_that_stands_still_is_refused_before_training(tmp_path, capsys):
    """A 20 s slice of idle has MPG 0: it is refused up front, naming the cycle, instead of
    dividing by zero after the warm start."""
    idle = tmp_path / "idle.csv"
    idle.write_text("time_s,speed_mps\n0,0\n10,0.5\n20,0\n")
    assert main(["--preset", "smoke", "--cycle", str(idle), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "cycle idle covers 5 m in 20 s" in err and "at least 10 m" in err
    assert not (tmp_path / "r").exists()
