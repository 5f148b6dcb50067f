"""The Ray paths on a local Ray (2 CPUs, 127.0.0.1): same results as the serial commands.

One Ray instance serves the whole module (session fixture ``ray_local``); the sweep runs real
``ecoshift train`` processes of a tiny config, so these tests are marked slow.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scale_helpers import needs_ray

pytestmark = [needs_ray, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]


def _strip_wall(doc):
    if isinstance(doc, dict):
        return {k: _strip_wall(v) for k, v in doc.items() if k != "wall_time_s"}
    if isinstance(doc, list):
        return [_strip_wall(v) for v in doc]
    return doc


def _table_without_wall(text: str) -> list[str]:
    # the last column is the measured wall time; every other character must match
    return [line.rsplit(maxsplit=1)[0] if line[:1].isalnum() and "MPG" not in line else line
            for line in text.splitlines() if not line.startswith("wrote ")]  # fmt: skip


def test_ray_binds_loopback_only(ray_local):
    assert ray_local.util.get_node_ip_address() == "127.0.0.1"
    nodes = ray_local.nodes()
    assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"]
    assert ray_local.cluster_resources()["CPU"] == 2
    listen = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True).stdout
    ray_lines = [ln for ln in listen.splitlines() if any(
        k in ln for k in ("raylet", "gcs_server", "ray::"))]  # fmt: skip
    assert ray_lines, listen
    for ln in ray_lines:
        local = ln.split()[3]
        assert local.startswith(("127.0.0.1:", "[::ffff:127.0.0.1]:")), ln


def test_evaluate_grid_on_ray_equals_serial(ray_local, tmp_path, capsys):
    from plant_sim.evaluate import main

    ramp = tmp_path / "ramp.csv"
    ramp.write_text("time_s,speed_mps\n0,0\n15,11\n45,11\n60,0\n62,0\n")
    wave = tmp_path / "wave.csv"
    wave.write_text("time_s,speed_mps\n0,0\n10,6\n20,3\n35,9\n50,0\n52,0\n")
    hill = tmp_path / "hill.csv"
    hill.write_text("position_m,grade_pct\n0,0\n60,4\n3000,-2\n")
    grid = ["--controller", "dp", "--controller", str(REPO / "policies" / "rl_a.onnx"),
            "--cycle", str(ramp), "--cycle", str(wave), "--grade", "flat", "--grade", str(hill),
            "--mass", "13000"]  # fmt: skip
    out = {}
    tables = {}
    for mode, extra in (("serial", []), ("ray", ["--ray"])):
        capsys.readouterr()
        argv = [*grid, "--json", str(tmp_path / f"{mode}.json"), "--traces", str(tmp_path / mode)]
        assert main([*argv, *extra]) == 0
        tables[mode] = capsys.readouterr().out
        out[mode] = json.loads((tmp_path / f"{mode}.json").read_text())
    assert len(out["ray"]["runs"]) == 4
    assert _strip_wall(out["ray"]) == _strip_wall(out["serial"])
    assert _table_without_wall(tables["ray"]) == _table_without_wall(tables["serial"])
    names = sorted(p.name for p in (tmp_path / "serial").iterdir())
    assert len(names) == 8 and names == sorted(p.name for p in (tmp_path / "ray").iterdir())
    for name in names:
        a, b = np.load(tmp_path / "serial" / name), np.load(tmp_path / "ray" / name)
        assert a.files == b.files
        for k in a.files:
            assert np.array_equal(a[k], b[k], equal_nan=True), (name, k)


def test_evaluate_ray_errors_are_one_line(ray_local, tmp_path, capsys):
    from plant_sim.evaluate import main

    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,speed_mps\n0,0\n1,fast\n")
    assert main(["--cycle", str(bad), "--ray"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "line 3" in err and "Traceback" not in err


def _write_fleet(root: Path) -> list[Path]:
    from canlog import synth
    from controller import layout

    layouts, _ = layout.compile_database(
        layout.load_database(layout.default_dbc_path()), skip_unsupported=True
    )
    logs = root / "fleet"
    (logs / "depot2").mkdir(parents=True)
    paths = [logs / "a.log", logs / "b.log", logs / "depot2" / "c.log"]
    for i, p in enumerate(paths):
        synth.write_candump(p, layouts, 6000 + 1000 * i, seed=11 + i)
    with open(paths[1], "a") as fh:  # a bad line and an unknown ID: counted, never lost
        fh.write("this is not a frame\n(1700009999.000000) can0 1ABCDEF0#0102\n")
    return paths


def _decode(argv: list[str]) -> int:
    from canlog.cli import decode_main

    return decode_main(argv)


def test_decode_dataset_on_ray_equals_serial(ray_local, tmp_path, capsys):
    import pyarrow.dataset as pads
    import pyarrow.parquet as pq

    paths = _write_fleet(tmp_path)
    ds_dir = tmp_path / "ds"
    assert _decode([str(tmp_path / "fleet"), "--ray", "-o", str(ds_dir),
                    "--summary-json", str(tmp_path / "ray.json"), "-q"]) == 0  # fmt: skip
    merged = json.loads((tmp_path / "ray.json").read_text())
    assert [Path(f["path"]).name for f in merged["files"]] == ["a.log", "b.log", "c.log"]
    # each file's partitions are what the serial decoder writes for that file, byte for value
    for p in paths:
        serial_dir = tmp_path / f"serial_{p.stem}"
        assert _decode([str(p), "-o", str(serial_dir), "-q"]) == 0
        written = sorted(serial_dir.glob("*.parquet"))
        assert written
        for f in written:
            part = ds_dir / f.stem / f"file={p.name}" / "part-0.parquet"
            a, b = pq.read_table(part), pq.read_table(f)
            assert a.equals(b) and a.schema.metadata == b.schema.metadata, (p, f.stem)
        n_parts = len(list(ds_dir.glob(f"*/file={p.name}/part-0.parquet")))
        assert n_parts == len(written)
    assert not (ds_dir / ".staging").exists()
    # the merged summary counts what the serial decoder counts over all files
    assert _decode([*map(str, paths), "--summary-json", str(tmp_path / "ser.json"), "-q"]) == 0
    serial = json.loads((tmp_path / "ser.json").read_text())
    for key in ("frames", "decoded_frames", "unknown_frames", "bad_records", "remote_frames"):
        assert merged[key] == serial[key], key
    assert merged["bad_records"] == 1 and merged["unknown_frames"] == 1
    by_name = {m["name"]: m for m in serial["messages"]}
    for m in merged["messages"]:
        s = by_name[m["name"]]
        for key in ("frames", "decoded", "nulls", "source_addresses", "first_s", "last_s"):
            assert m[key] == s[key], (m["name"], key)
    # one dataset per message, partitioned by file
    eec1 = pads.dataset(ds_dir / "EEC1", partitioning="hive").to_table()
    assert eec1.num_rows == by_name["EEC1"]["decoded"]
    assert set(eec1.column("file").to_pylist()) == {"a.log", "b.log", "c.log"}


def test_decode_ray_bad_input_is_one_line(ray_local, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _decode([str(empty), "--ray"]) == 2
    assert "no log files" in capsys.readouterr().err
    assert _decode([str(tmp_path / "x.log"), "--ray", "--wide", "-o", "w.parquet"]) == 2
    assert "--wide" in capsys.readouterr().err


@pytest.fixture(scope="module")
def sweep_run(ray_local, tmp_path_factory):
    """A 3-trial sweep of a tiny config: two good seeds and one whose cycle file is missing."""
    sys.path.insert(0, str(REPO / "tests" / "training"))
    from train_helpers import write_slice

    from ecoshift.scale.sweep import main

    root = tmp_path_factory.mktemp("sweep")
    cycle = write_slice(root / "slice.csv", 30.0)  # (20 s: baseline MPG 0, train fails)
    cfg = root / "sweep.toml"
    cfg.write_text(
        f'[train]\ncycles = 1\ncycle = "{cycle}"\nnum-envs = 2\nenv-steps-per-update = 40\n'
        "critic-warmup-updates = 2\nbc-steps = 5\nseed = 1\n"
        "[grid]\nreward = ['A', 'B']\n"
        f'[[trials]]\nreward = "A"\ncycle = "{root / "missing.csv"}"\n'
    )
    out = root / "out"
    code = main(["--config", str(cfg), "--out", str(out), "--retries", "1", "--no-progress"])
    return code, out, cfg


def _results(out: Path) -> dict[str, dict]:
    with open(out / "results.csv", newline="") as f:
        return {r["trial"]: r for r in csv.DictReader(f)}


def test_sweep_trains_each_trial_in_its_own_run_dir(sweep_run):
    _, out, _ = sweep_run
    rows = _results(out)
    good = [r for r in rows.values() if r["cycle"].endswith("slice.csv")]
    assert sorted(r["reward"] for r in good) == ["A", "B"]
    for r in good:
        assert r["status"] == "ok" and r["attempts"] == "1"
        run = out / "trials" / r["trial"]
        assert (run / "last.pt").is_file() and (run / "best.pt").is_file()
        assert float(r["eval_accel_rmse"]) > 0 and r["best_cycle"] != ""
    md = (out / "results.md").read_text()
    assert all(r["trial"] in md for r in rows.values())
    assert (out / "pareto.png").stat().st_size > 5000


def test_sweep_reports_a_failing_trial_and_finishes_the_others(sweep_run):
    code, out, _ = sweep_run
    assert code == 1
    rows = _results(out)
    (bad,) = [r for r in rows.values() if r["cycle"].endswith("missing.csv")]
    assert bad["status"] == "failed" and bad["attempts"] == "2"  # retried once
    assert "missing.csv" in bad["error"] and "exit code 2" in bad["error"]
    state = json.loads((out / "sweep.json").read_text())
    assert state["results"][bad["trial"]]["status"] == "failed"
    assert sum(r["status"] == "ok" for r in rows.values()) == 2


def test_sweep_resume_reruns_only_unfinished_trials(sweep_run):
    from ecoshift.scale.sweep import main

    _, out, cfg = sweep_run
    rows = _results(out)
    logs = {n: (out / "trials" / f"{n}.log").read_text() for n in rows}
    assert main(["--config", str(cfg), "--out", str(out)]) == 2  # never overwrites a sweep
    assert main(["--out", str(out), "--resume", "--retries", "0", "--no-progress"]) == 1
    for name, r in rows.items():
        now = (out / "trials" / f"{name}.log").read_text()
        if r["status"] == "ok":
            assert now == logs[name]  # finished: not run again
        else:
            assert now.startswith(logs[name]) and now.count("=== attempt") == 3


def test_collect_pairs_run_in_parallel_each_on_its_own_hub(ray_local, tmp_path):
    from training.collect import main

    out = tmp_path / "logs"
    argv = ["--ray", "--policy", "baseline", "--cycle", "nycc", "--seeds", "1", "2",
            "--max-periods", "60", "--out", str(out), "--format", ".log",
            "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    runs = manifest["runs"]
    assert [(r["cycle"], r["seed"]) for r in runs] == [("nycc", 1), ("nycc", 2)]
    hubs = {r["commands"]["plant"].split(" -c ")[1].split()[0] for r in runs}
    assert len(hubs) == 2 and all(h.startswith("ws://127.0.0.1:") for h in hubs)
    for r in runs:
        assert r["frames"] > 100 and (out / r["log"]).is_file()
        assert r["commands"]["plant"].split(" -c ")[1].split()[0] in r["commands"]["controller"]
    assert manifest["frames"] == sum(r["frames"] for r in runs)
    assert main([*argv[:-1], "-i", "socketcan"]) == 2  # pairs never share a bus
