"""``ecoshift report`` on a 60-s cycle CSV with a tiny trained policy: Markdown, JSON, PNGs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from train_helpers import tiny_args, write_slice

from training.report import build_report, main
from training.train import main as train_main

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
