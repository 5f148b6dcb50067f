"""``ecoshift decode`` / ``ecoshift plot`` end to end: files written, read back, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.csv as pcsv
import pyarrow.parquet as pq
import pytest
from logdecode_helpers import to_messages, write_log

from canlog import decode_file, synth
from canlog.cli import decode_main, plot_main


@pytest.fixture
def log_path(tmp_path, frames_10k):
    path = tmp_path / "run.log"
    write_log(path, to_messages(frames_10k))
    return path


def test_per_message_parquet_matches_memory(tmp_path, log_path, project_db) -> None:
    out = tmp_path / "out"
    js = tmp_path / "summary.json"
    assert decode_main([str(log_path), "-o", str(out), "--summary-json", str(js), "-q"]) == 0
    tables, _ = decode_file(log_path, project_db)
    files = sorted(p.stem for p in out.glob("*.parquet"))
    assert files == sorted(tables)
    t = pq.read_table(out / "EEC1.parquet")
    mem = tables["EEC1"]
    assert t.column("timestamp").to_numpy().tolist() == mem.timestamp_s.tolist()
    assert t.column("source_address").to_numpy().tolist() == mem.source_address.tolist()
    speed = t.column("EngSpeed")
    assert speed.null_count == int((~mem.valid("EngSpeed")).sum())
    # some EEC1 column holds nulls in random payloads (N/A ranges), and Parquet keeps them all
    null_cols = [c for c in mem.columns if int((~mem.valid(c)).sum()) > 0]
    assert null_cols
    assert all(t.column(c).null_count == int((~mem.valid(c)).sum()) for c in null_cols)
    got = np.array(speed.to_pylist(), dtype=object)
    ok = mem.valid("EngSpeed")
    assert (got[ok] == mem.values("EngSpeed")[ok]).all()
    assert all(v is None for v in got[~ok])
    assert t.schema.field("EngSpeed").metadata == {b"unit": b"rpm"}
    assert str(t.schema.field("EngTorqueMode").type) == "uint8"
    summary = json.loads(js.read_text())
    assert summary["frames"] == 10_000 and summary["decoded_frames"] == 10_000
    assert {m["name"] for m in summary["messages"]} == set(tables)
    eec1 = next(m for m in summary["messages"] if m["name"] == "EEC1")
    assert eec1["pgn"] == 0xF004 and eec1["rate_hz"] > 0


def test_csv_files_named_after_the_output(tmp_path, log_path, project_db) -> None:
    out = tmp_path / "res" / "run.csv"
    assert decode_main([str(log_path), "-o", str(out), "--messages", "ETC2,CCVS1", "-q"]) == 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["run.CCVS1.csv", "run.ETC2.csv"]
    t = pcsv.read_csv(out.parent / "run.CCVS1.csv")
    tables, _ = decode_file(log_path, project_db)
    mem = tables["CCVS1"]
    col = t.column("WheelBasedVehicleSpeed").to_pylist()
    ok = mem.valid("WheelBasedVehicleSpeed")
    assert [v for v, k in zip(col, ok) if k] == mem.values("WheelBasedVehicleSpeed")[ok].tolist()
    assert all(v is None for v, k in zip(col, ok) if not k)


def test_wide_table_holds_last_value_and_expires(tmp_path, project_db) -> None:
    # EEC1 every 20 ms for 1 s, then silent for 1 s; ETC2 every 100 ms for 2 s
    lines = []
    for i in range(50):
        speed = 800 + 10 * i
        raw = int(speed / 0.125)
        lines.append((0.02 * i, f"0CF00400#FFFFFF{raw & 0xFF:02X}{raw >> 8:02X}FFFFFF"))
    for i in range(20):
        lines.append((0.1 * i + 0.005, f"18F00503#{i + 125:02X}FFFF{i + 125:02X}FFFFFFFF"))
    lines.sort()
    path = tmp_path / "w.log"
    path.write_text("".join(f"({1000 + t:.6f}) can0 {f}\n" for t, f in lines))
    out = tmp_path / "wide.parquet"
    assert decode_main([str(path), "-o", str(out), "--wide", "--period", "0.05", "-q"]) == 0
    t = pq.read_table(out)
    ts = t.column("timestamp").to_numpy()
    assert np.allclose(np.diff(ts), 0.05) and ts[0] == 1000.0
    speed = t.column("EEC1.EngSpeed").to_pylist()
    gear = t.column("ETC2.TransCurrentGear").to_pylist()
    for k, tk in enumerate(ts):
        rel = tk - 1000
        i = int(np.floor(rel / 0.02 + 1e-9))
        if rel - 0.02 * min(i, 49) <= 0.06 + 1e-9:  # EEC1 timeout 60 ms in the DBC
            assert speed[k] == 800 + 10 * min(i, 49), (k, rel)
        else:
            assert speed[k] is None, (k, rel)
        j = int(np.floor((rel - 0.005) / 0.1 + 1e-9))
        assert gear[k] == (None if j < 0 else min(j, 19)), (k, rel)


def test_plot_writes_png_with_several_signals(tmp_path, log_path, capsys) -> None:
    out = tmp_path / "p.png"
    code = plot_main(
        [
            str(log_path),
            "--signal",
            "EngSpeed",
            "-s",
            "CCVS1.WheelBasedVehicleSpeed",
            "-s",
            "TransCurrentGear",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    blob = out.read_bytes()
    assert blob[:8] == b"\x89PNG\r\n\x1a\n" and len(blob) > 20_000
    assert "EEC1.EngSpeed" in capsys.readouterr().out


def test_errors_name_the_problem(tmp_path, log_path, capsys) -> None:
    assert decode_main([str(tmp_path / "missing.log")]) == 2
    assert "missing.log" in capsys.readouterr().err
    assert decode_main([str(tmp_path / "x.mf5")]) == 2
    assert "unknown log format" in capsys.readouterr().err
    assert plot_main([str(log_path), "-s", "NoSuchSignal", "-o", str(tmp_path / "a.png")]) == 2
    assert "NoSuchSignal" in capsys.readouterr().err
    assert decode_main([str(log_path), "--wide", "-o", str(tmp_path / "dir")]) == 2
    assert "--wide" in capsys.readouterr().err


def test_strict_exit_code(tmp_path, log_path) -> None:
    assert decode_main([str(log_path), "--strict", "-q"]) == 0
    with open(log_path, "a") as fh:
        fh.write("not a frame\n")
    assert decode_main([str(log_path), "--strict", "-q"]) == 1
    assert decode_main([str(log_path), "-q"]) == 0


def test_progress_bar_when_asked(log_path, capsys) -> None:
    assert decode_main([str(log_path), "--progress", "-q"]) == 0
    assert "decoding" in capsys.readouterr().err


def test_imports_stay_light() -> None:
    code = (
        "import sys, canlog, canlog.cli;"
        "bad = [m for m in ('torch', 'pyarrow', 'matplotlib') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_synth_writer_is_byte_identical_to_python_can(tmp_path, project_layouts) -> None:
    batch = synth.random_frames(project_layouts, 3000, seed=5, random_sa=True)
    path = tmp_path / "pc.log"
    write_log(path, to_messages(batch))
    assert path.read_bytes() == synth.candump_bytes(batch)


def test_plot_legend_keeps_to_ten_entries_for_many_source_addresses() -> None:
    """A fuzzed or busy log has one line per source address: the legend names the first nine
    and counts the rest, instead of growing taller than the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from canlog.plot import LEGEND_MAX, _legend

    fig, ax = plt.subplots()
    for sa in range(30):
        ax.plot([0, 1], [sa, sa], label=f"EEC1.EngSpeed SA 0x{sa:02X}")
    _legend(ax)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    plt.close(fig)
    assert len(texts) == LEGEND_MAX
    assert texts[0] == "EEC1.EngSpeed SA 0x00" and texts[-1] == "... and 21 more lines"
