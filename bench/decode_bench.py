"""Log decoder speed against python-can + cantools, side by side in one run (issue 7 targets).

    python bench/decode_bench.py                 # candump 2M frames, BLF/ASC 300k frames
    python bench/decode_bench.py --frames 5e6    # bigger candump log
    python bench/decode_bench.py --rss           # + peak RSS decoding a 10M-frame log to Parquet

Targets: candump end to end >= 3M frames/s and >= 20x python-can ``LogReader`` + cantools
``decode_message``; BLF and ASC readers >= 2x python-can's. The anchors are measured here, on
this machine, in this run (on the first ``--anchor-frames`` frames: their per-frame cost does
not depend on the log size). All logs are written to ``--workdir`` and deleted afterwards.
"""

from __future__ import annotations

import argparse
import itertools
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can

from canlog import pipeline, sinks, sources, synth
from canlog.frames import concat_batches
from controller import layout


def _rate(n: int, dt: float) -> float:
    return n / dt if dt > 0 else float("inf")


def _row(name: str, n: int, dt: float, anchor: float | None) -> str:
    ratio = f"{_rate(n, dt) / anchor:7.1f}x" if anchor else "  anchor"
    return f"  {name:<50}{n:>11,}{dt:>9.2f} s{_rate(n, dt) / 1e6:>9.2f} M/s {ratio}"


def anchor_candump(path: Path, db, limit: int) -> tuple[int, float]:
    """python-can LogReader + cantools Database.decode_message (exact IDs, as cantools needs)."""
    t = time.perf_counter()
    n = 0
    for msg in itertools.islice(can.LogReader(str(path)), limit):
        db.decode_message(msg.arbitration_id, msg.data)
        n += 1
    return n, time.perf_counter() - t


def anchor_reader(path: Path, limit: int | None = None) -> tuple[int, float]:
    t = time.perf_counter()
    n = sum(1 for _ in itertools.islice(can.LogReader(str(path)), limit))
    return n, time.perf_counter() - t


def ours_reader(path: Path, repeat: int = 3) -> tuple[int, float]:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        batch = concat_batches([w() for w in sources.work_items(path)])
        best = min(best, time.perf_counter() - t)
    return len(batch), best


def ours_decode(
    path: Path, dbc, workers: int, out: Path | None, repeat: int = 3, **sink_kw
) -> tuple[int, float]:
    """Best of ``repeat`` runs (the machine is shared; the best run is the least disturbed)."""
    best = float("inf")
    for _ in range(repeat):
        sink_list = [sinks.MessageFilesSink(out, "parquet", **sink_kw)] if out is not None else []
        t = time.perf_counter()
        summary = pipeline.decode_logs(
            [path], dbc, sink_list, pipeline.DecodeOptions(workers=workers, progress=False)
        )
        best = min(best, time.perf_counter() - t)
        ok = summary.bad_count == 0 and summary.decoded_frames == summary.frames
        assert ok, summary.render()
    return summary.frames, best


def rss_check(workdir: Path, layouts, frames: int) -> None:
    log = workdir / "rss_10M.log"
    out = workdir / "rss_out"
    print(f"\nRSS: writing a {frames / 1e6:.0f}M-frame candump log ...", flush=True)
    synth.write_candump(log, layouts, frames, seed=99)
    size_gb = log.stat().st_size / 1e9
    # VmHWM of the child itself: ru_maxrss of a child would include this (big) process's
    # memory at fork time.
    code = (
        "import sys; from canlog.cli import decode_main; "
        "rc = decode_main(sys.argv[1:]); "
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]; "
        "print(hwm.split()[1], file=sys.stderr); sys.exit(rc)"
    )
    cmd = [sys.executable, "-c", code, str(log), "-o", str(out), "-q", "--no-progress"]
    t = time.perf_counter()
    res = subprocess.run(
        cmd, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True
    )
    dt = time.perf_counter() - t
    peak_mb = int(res.stderr.strip().splitlines()[-1]) / 1024 if res.returncode == 0 else -1
    written = sum(p.stat().st_size for p in out.glob("*.parquet")) / 1e6
    print(
        f"  decode {size_gb:.2f} GB ({frames:,} frames) -> Parquet ({written:.0f} MB): "
        f"exit {res.returncode}, {dt:.1f} s, {frames / dt / 1e6:.2f} M frames/s, "
        f"peak RSS {peak_mb:.0f} MB (target <= 1024 MB)"
    )
    if res.returncode:
        print(res.stderr[-2000:])
    log.unlink()
    for p in out.glob("*"):
        p.unlink()
    out.rmdir()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=float, default=2e6, help="candump log size (frames)")
    ap.add_argument("--binary-frames", type=float, default=3e5, help="BLF / ASC log size")
    ap.add_argument(
        "--anchor-frames",
        type=int,
        default=150_000,
        help="frames the python-can + cantools anchor decodes",
    )
    ap.add_argument("--rss", action="store_true", help="also the 10M-frame peak RSS check")
    ap.add_argument("--rss-frames", type=float, default=1e7)
    ap.add_argument("--workdir", default=tempfile.gettempdir())
    args = ap.parse_args(argv)
    pipeline.tune_malloc()
    work = Path(args.workdir) / f"decode_bench_{os.getpid()}"
    work.mkdir(parents=True, exist_ok=True)
    db = layout.load_database()
    layouts, _ = layout.compile_database(db, skip_unsupported=True)
    n = int(args.frames)
    nb = int(args.binary_frames)
    print(
        f"python {sys.version.split()[0]}, python-can {can.__version__}, "
        f"{os.cpu_count()} CPUs; logs in {work}"
    )
    print(f"  {'':<50}{'frames':>11}{'time':>11}{'rate':>13} vs anchor")
    print("  (ours: best of 3 runs; anchors: one run on the first --anchor-frames frames)")
    try:
        log = work / "bench.log"
        synth.write_candump(log, layouts, n, seed=1)
        print(f"candump .log ({log.stat().st_size / 1e6:.0f} MB, project DBC, all 19 messages)")
        an, at = anchor_candump(log, db, args.anchor_frames)
        anchor = _rate(an, at)
        print(_row("python-can LogReader + cantools decode_message", an, at, None))
        for workers in (1, 2):
            fn, ft = ours_decode(log, db, workers, None)
            print(
                _row(
                    f"decode, {workers} thread{'s' if workers > 1 else ''}, summary only",
                    fn,
                    ft,
                    anchor,
                )
            )
        out = work / "parquet"
        for label, kw in (
            ("zstd (default)", {}),
            ("uncompressed", {"compression": None, "use_dictionary": False}),
        ):
            fn, ft = ours_decode(log, db, 2, out, **kw)
            size = sum(p.stat().st_size for p in out.glob("*")) / 1e6
            print(_row(f"decode -> Parquet, {label}, {size:.0f} MB", fn, ft, anchor))
            for p in out.glob("*"):
                p.unlink()
        log.unlink()

        batch = synth.random_frames(layouts, nb, seed=2, start_s=1_700_000_000.0)
        msgs = [
            can.Message(
                timestamp=t,
                arbitration_id=i,
                is_extended_id=e,
                data=batch.data[k, :ln].tobytes(),
                channel=0,
            )
            for k, (t, i, e, ln) in enumerate(
                zip(
                    batch.timestamp_s.tolist(),
                    batch.can_id.tolist(),
                    batch.is_extended.tolist(),
                    batch.length.tolist(),
                )
            )
        ]
        for suffix in (".blf", ".asc"):
            path = work / f"bench{suffix}"
            with can.Logger(str(path)) as w:
                for m in msgs:
                    w.on_message_received(m)
            print(f"{suffix} ({path.stat().st_size / 1e6:.0f} MB, written by python-can)")
            rn, rt = anchor_reader(path)
            print(
                _row(f"python-can {'BLFReader' if suffix == '.blf' else 'ASCReader'}", rn, rt, None)
            )
            on, ot = ours_reader(path)
            assert on == rn, (on, rn)
            print(_row("ecoshift reader", on, ot, _rate(rn, rt)))
            dn, dt = ours_decode(path, db, 2, None)
            print(_row("ecoshift decode end to end (read + decode)", dn, dt, _rate(rn, rt)))
            path.unlink()
        if args.rss:
            rss_check(work, layouts, int(args.rss_frames))
    finally:
        for p in sorted(work.rglob("*"), reverse=True):
            p.rmdir() if p.is_dir() else p.unlink()
        work.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
