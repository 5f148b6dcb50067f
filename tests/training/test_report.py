"""``ecoshift report`` on a 60-s cycle CSV with a tiny trained policy: Markdown, JSON, PNGs;
the same-motion ceiling and headroom share, the baseline's q_c sweep, seed spreads, the Pareto
figure."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from train_helpers import tiny_args, write_slice

from training.report import SPREAD_METRICS, build_report, main
from training.train import main as train_main

sys.path.insert(0, str(Path(__file__).parents[1] / "controller"))
from policy_factory import write_policy

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("rep")
    csv = write_slice(root / "user_slice.csv")
    policy = root / "p" / "tiny_a.onnx"
    assert train_main(tiny_args(csv, root / "run", 1, "--export", str(policy))) == 0
    return csv, policy


def test_report_writes_markdown_json_and_plots(tmp_path, tiny_policy):
    csv, policy = tiny_policy
    out = tmp_path / "report"
    doc = build_report(out, [str(csv)], {"rl_a": policy}, progress=False, command="test")
    assert doc["controllers"] == ["baseline", "dp", "rl_a"]
    rows = doc["cycles"]["user_slice"]
    assert set(rows) == {"baseline", "dp", "rl_a"}
    assert rows["baseline"]["mpg_pct_vs_baseline"] == 0.0
    for r in rows.values():
        for key in ("mpg", "accel_rmse", "shifts", "collisions", "mpg_pct_vs_baseline"):
            assert r[key] is not None, key
    on_disk = json.loads((out / "table2.json").read_text())
    assert on_disk["cycles"] == doc["cycles"]
    assert on_disk["policies"]["rl_a"]["sha256"] == doc["policies"]["rl_a"]["sha256"]
    md = (out / "table2.md").read_text()
    assert "## user_slice" in md
    for label in ("| Baseline |", "| DP-oracle shifting |", "| RL A |"):
        assert label in md
    pct = f"{rows['rl_a']['mpg_pct_vs_baseline']:+.2f} %"
    assert pct in md
    for png in ("traces_user_slice.png", "bsfc_user_slice.png"):
        data = (out / png).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, png


def test_report_cli_refuses_a_modified_policy(tmp_path, tiny_policy, capsys):
    csv, policy = tiny_policy
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(policy.read_bytes()[:-10])
    (tmp_path / "bad.manifest.json").write_text(
        policy.with_name("tiny_a.manifest.json").read_text()
    )
    code = main(["--out", str(tmp_path / "o"), "--cycle", str(csv), "--policy-a", str(bad),
                 "--no-dp", "--no-progress"])  # fmt: skip
    assert code == 2
    assert "bad.onnx" in capsys.readouterr().err


def test_report_cli_rejects_a_malformed_cycle(tmp_path, capsys):
    broken = tmp_path / "broken.csv"
    broken.write_text("time_s,speed_mps\n0,0\n1,abc\n")
    code = main(["--out", str(tmp_path / "o"), "--cycle", str(broken), "--no-dp",
                 "--no-progress", "--policy-a", str(tmp_path / "none.onnx")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "broken.csv" in err


def _seed_files(root: Path, family: str, seeds: tuple[int, ...]) -> list[Path]:
    """Small untrained actors (distinct weights per seed) that mostly hold their gear."""
    root.mkdir(parents=True, exist_ok=True)
    return [
        write_policy(root / f"{family}_seed{s}.onnx", seed=s, hold_bias=3.0, metadata={
            "provenance": {"command": "tests", "seed": s}})
        for s in seeds
    ]  # fmt: skip


@pytest.fixture(scope="module")
def seeded_report(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("seeded")
    csv = write_slice(root / "user_slice.csv")
    seeds_a = _seed_files(root / "seeds", "rl_a", (1, 2, 3))
    seeds_b = _seed_files(root / "seeds", "rl_b", (7, 8))
    out = root / "report"
    doc = build_report(
        out, [str(csv)], {"rl_a": seeds_a[0]}, seeds={"rl_a": seeds_a, "rl_b": seeds_b},
        progress=False, command="test",
    )  # fmt: skip
    return out, doc


def _share(mpg: float, base: float, ceiling: float) -> float:
    return 100.0 * (mpg - base) / (ceiling - base)


def test_ceiling_column_and_headroom_share(seeded_report):
    out, doc = seeded_report
    rows = doc["cycles"]["user_slice"]
    base = rows["baseline"]["mpg"]
    ceil = doc["ceilings"]["user_slice"]
    assert ceil["mpg"] > base
    assert ceil["gain_pct"] == pytest.approx(100.0 * (ceil["mpg"] / base - 1.0))
    assert ceil["baseline_mpg"] == base
    assert rows["baseline"]["headroom_share_pct"] == 0.0
    others = [r for k, r in rows.items() if k != "baseline"]
    others += doc["baseline_sweep"]["cycles"]["user_slice"]
    others += [r for f in doc["seeds"].values() for r in f["cycles"]["user_slice"]["rows"]]
    for r in others:
        assert r["headroom_share_pct"] == pytest.approx(_share(r["mpg"], base, ceil["mpg"]))
    md = (out / "table2.md").read_text()
    assert "## Headroom: baseline → same-motion ceiling" in md
    assert f"| user_slice | {base:.3f} | {ceil['mpg']:.3f} | {ceil['gain_pct']:+.2f} % |" in md
    assert f"{rows['dp']['headroom_share_pct']:.1f} %" in md


def test_shift_cost_sweep_draws_the_baseline_family_in_a_pareto_png(seeded_report):
    out, doc = seeded_report
    sweep = doc["baseline_sweep"]["cycles"]["user_slice"]
    assert [p["shift_cost_gps"] for p in sweep] == [0.0, 0.04, 0.08, 0.16, 0.32, 0.64]
    assert len({(p["mpg"], p["accel_rmse"], p["shifts"]) for p in sweep}) >= 5
    base = doc["cycles"]["user_slice"]["baseline"]
    (ref,) = [p for p in sweep if p["shift_cost_gps"] == doc["baseline_sweep"][
        "reference_shift_cost_gps"]]  # fmt: skip
    assert (ref["mpg"], ref["shifts"]) == (base["mpg"], base["shifts"])  # same controller
    assert sweep[0]["shifts"] > sweep[-1]["shifts"]
    data = (out / "pareto.png").read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 20_000
    md = (out / "table2.md").read_text()
    assert "![pareto](pareto.png)" in md
    assert f"| 0.64 | {sweep[-1]['mpg']:.3f} |" in md


def test_seed_spread_is_min_max_of_the_per_seed_rows(seeded_report):
    out, doc = seeded_report
    on_disk = json.loads((out / "table2.json").read_text())
    assert on_disk["seeds"] == doc["seeds"]
    fam = doc["seeds"]["rl_a"]
    assert fam["error_bars"] == "min/max"
    assert [f["seed"] for f in fam["files"]] == [1, 2, 3]
    entry = fam["cycles"]["user_slice"]
    assert len(entry["rows"]) == 3
    for metric in SPREAD_METRICS:
        vals = [r[metric] for r in entry["rows"]]
        sp = entry["spread"][metric]
        assert sp["min"] == min(vals) and sp["max"] == max(vals), metric
        assert sp["mean"] == pytest.approx(float(np.mean(vals))), metric
    gains = entry["spread"]["mpg_pct_vs_baseline"]
    assert gains["min"] < gains["max"]  # the seeds differ: the bars have a length
    # the shipped RL A here is seed 1: its row and seed 1's row are the same run
    assert entry["rows"][0]["mpg"] == doc["cycles"]["user_slice"]["rl_a"]["mpg"]
    assert len(doc["seeds"]["rl_b"]["cycles"]["user_slice"]["rows"]) == 2
    md = (out / "table2.md").read_text()
    assert "## Seed spread" in md
    assert (
        f"| user_slice | RL A | 3 | {gains['mean']:+.2f} % | {gains['min']:+.2f} % | "
        f"{gains['max']:+.2f} % |"
    ) in md


def test_missing_seed_file_is_one_clear_line(tmp_path, capsys):
    csv = write_slice(tmp_path / "user_slice.csv")
    (good,) = _seed_files(tmp_path / "seeds", "rl_a", (1,))
    missing = tmp_path / "seeds" / "rl_a_seed2.onnx"
    out = tmp_path / "o"
    code = main(["--out", str(out), "--cycle", str(csv), "--policy-a", str(good),
                 "--seeds-a", str(good), str(missing), "--no-progress"])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # no notes about other inputs beside the error
    assert err[0].startswith("ecoshift report: error: RL A seed policy: ")
    assert str(missing) in err[0] and "no such policy file" in err[0]
    assert not out.exists()  # refused before any work
    code = main(["--out", str(out), "--cycle", str(csv), "--shift-costs", "0.08", "-1"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ecoshift report: error: --shift-costs: q_c must be a finite number >= 0 g/s, "
                   "got -1.0"]  # fmt: skip
    assert not out.exists()


def test_cli_takes_default_seed_files_and_shift_costs(tmp_path, monkeypatch, capsys):
    csv = write_slice(tmp_path / "user_slice.csv")
    seeds = _seed_files(tmp_path / "policies" / "seeds", "rl_a", (4, 5))
    monkeypatch.chdir(tmp_path)
    code = main(["--out", "o", "--cycle", str(csv), "--no-dp", "--no-progress",
                 "--policy-a", str(seeds[0]), "--policy-b", str(seeds[1]),
                 "--shift-costs", "0", "0.08", "0.32"])  # fmt: skip
    assert code == 0
    captured = capsys.readouterr()
    assert "no policies/seeds/rl_b_seed*.onnx" in captured.err
    assert "RL A seeds" in captured.out
    doc = json.loads((tmp_path / "o" / "table2.json").read_text())
    assert [f["path"] for f in doc["seeds"]["rl_a"]["files"]] == [
        str(p.relative_to(tmp_path)) for p in seeds
    ]
    assert "rl_b" not in doc["seeds"]
    sweep = doc["baseline_sweep"]["cycles"]["user_slice"]
    assert [p["shift_cost_gps"] for p in sweep] == [0.0, 0.08, 0.32]
    assert all(math.isfinite(p["mpg"]) for p in sweep)
