"""Log decoder speed as the user runs it: the whole ``ecoshift decode`` CLI process (start-up,
DBC load and JIT included) beside the in-process figure and the python-can + cantools anchor,
all measured in the same run, with ratios (issue 12 targets).

    python bench/decode_bench.py                 # 6M-frame candump logs: clean, 5 % malformed,
                                                 # 30 % BAM traffic; BLF/ASC readers (300k)
    python bench/decode_bench.py --frames 2e6 --skip-readers      # quicker
    python bench/decode_bench.py --rss           # + peak RSS decoding a 10M-frame log to Parquet

Targets (wall time of the CLI process, 2 cores): >= 3 M frames/s to Parquet on the clean log,
>= 2 M/s with 5 % malformed records, >= 1 M/s with 30 % TP traffic, RSS <= 1 GB. The shared
machine is loaded by other jobs, so wall time depends on what else runs: every row also gives
the CPU time (user + sys of the process) and a rate per CPU-second, which moves much less, and
the ratios to the anchor measured in the same run. The CLI runs twice per log: the first run
may compile (numba kernels, DBC cache), the second is what a user sees from then on; both are
printed. Logs are written to ``--workdir`` and deleted afterwards.
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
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


def anchor_candump(path: Path, db, limit: int) -> tuple[int, float, float]:
    """python-can LogReader + cantools Database.decode_message (exact IDs, as cantools needs).

    Returns (frames, wall s, CPU s)."""
    t = time.perf_counter()
    c = time.process_time()
    n = 0
    for msg in itertools.islice(can.LogReader(str(path)), limit):
        db.decode_message(msg.arbitration_id, msg.data)
        n += 1
    return n, time.perf_counter() - t, time.process_time() - c


ROOT = Path(__file__).resolve().parents[1]


def cli_run(log: Path, out: Path, cache: Path, extra: tuple[str, ...] = ()) -> dict:
    """Run ``python -m ecoshift.cli decode LOG -o OUT -q`` as a user would; wall, CPU, RSS.

    CPU and peak RSS of that process come from ``/usr/bin/time`` (a tiny parent, so the RSS
    is the decoder's own); without it only the wall time is measured.
    """
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "ecoshift.cli", "decode", str(log), "-o", f"{out}/", "-q"]
    cmd += ["--no-progress", *extra]
    timer = shutil.which("time") or ("/usr/bin/time" if os.path.exists("/usr/bin/time") else None)
    stats = out.parent / "time.txt"
    if timer:
        cmd = [timer, "-f", "%U %S %M", "-o", str(stats), *cmd]
    # the bench's own caches (compiled DBC, numba kernels): the first run of all starts cold
    env = dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        ECOSHIFT_CACHE_DIR=str(cache),
        NUMBA_CACHE_DIR=str(cache / "numba"),
    )
    # An installed package has its bytecode compiled (pip does it); a development environment
    # with PYTHONDONTWRITEBYTECODE would compile every module of the checkout on every run
    # (~0.1 s a user never pays). The first run writes __pycache__ (git-ignored) like an import.
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    t = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    got = {"wall": wall, "cpu": None, "rss_mb": None, "rc": res.returncode, "err": res.stderr}
    if timer and stats.exists():
        user, sys_, kb = stats.read_text().split()[-3:]
        got.update(cpu=float(user) + float(sys_), rss_mb=int(kb) / 1024)
        stats.unlink()
    return got


def in_process(log: Path, db, out: Path) -> tuple[int, float, float]:
    """decode_logs to Parquet in this process (no start-up): (frames, wall s, CPU s)."""
    if out.exists():
        shutil.rmtree(out)
    t = time.perf_counter()
    c = time.process_time()
    summary = pipeline.decode_logs(
        [log],
        db,
        [sinks.MessageFilesSink(out, "parquet")],
        pipeline.DecodeOptions(progress=False),
    )
    return summary.frames + summary.bad_count, time.perf_counter() - t, time.process_time() - c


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


def _cli_row(name: str, n: int, got: dict, anchor: float, anchor_cpu: float) -> str:
    wall = got["wall"]
    cpu = got["cpu"]
    rate = _rate(n, wall)
    cells = f"  {name:<44}{n:>11,}{wall:>7.2f}s{rate / 1e6:>7.2f}{rate / anchor:>8.1f}x"
    if cpu:
        crate = _rate(n, cpu)
        cells += f"{cpu:>8.2f}{crate / 1e6:>9.2f}{crate / anchor_cpu:>6.1f}x"
    if got.get("rss_mb"):
        cells += f"{got['rss_mb']:>8.0f}"
    return cells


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
    ap.add_argument("--frames", type=float, default=6e6, help="candump log size (records)")
    ap.add_argument("--binary-frames", type=float, default=3e5, help="BLF / ASC log size")
    ap.add_argument(
        "--anchor-frames",
        type=int,
        default=150_000,
        help="frames the python-can + cantools anchor decodes",
    )
    ap.add_argument("--rss", action="store_true", help="also the 10M-frame peak RSS check")
    ap.add_argument("--skip-readers", action="store_true", help="no BLF / ASC reader rows")
    ap.add_argument("--rss-frames", type=float, default=1e7)
    ap.add_argument("--workdir", default=tempfile.gettempdir())
    args = ap.parse_args(argv)
    pipeline.tune_malloc()
    work = Path(args.workdir) / f"decode_bench_{os.getpid()}"
    work.mkdir(parents=True, exist_ok=True)
    db = layout.load_database()
    layouts, _ = layout.compile_database(db, skip_unsupported=True)
    pipeline.tune_malloc()
    n = int(args.frames)
    nb = int(args.binary_frames)
    print(
        f"python {sys.version.split()[0]}, python-can {can.__version__}, "
        f"{os.cpu_count()} CPUs; logs in {work}"
    )
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores: figures above ~2 are disturbed)")
    try:
        logs = []
        for label, kw in (
            ("clean", {}),
            ("5 % malformed (39-byte payloads)", {"malformed_every": 20}),
            ("30 % BAM traffic (EC1 from 200 SAs)", {"tp_fraction": 0.3}),
        ):
            path = work / f"bench_{len(logs)}.log"
            counts = synth.write_candump_mix(path, layouts, n, seed=1, **kw)
            logs.append((label, path, counts))
        an, at, ac = anchor_candump(logs[0][1], db, args.anchor_frames)
        anchor, anchor_cpu = _rate(an, at), _rate(an, ac)
        print(
            f"anchor: python-can LogReader + cantools decode_message, {an:,} frames: "
            f"{anchor / 1e6:.3f} M frames/s wall, {anchor_cpu / 1e6:.3f} M per CPU-s"
        )
        print(
            f"  {'candump log -> Parquet (zstd)':<44}{'records':>11}{'wall':>8}{'M/s':>7}"
            f"{'x anchor':>9}{'CPU s':>8}{'M/CPU-s':>9}{'x':>7}{'RSS MB':>8}"
        )
        out = work / "parquet"
        for label, path, counts in logs:
            records = counts["records"]
            size = path.stat().st_size / 1e6
            print(f"{label} ({records / 1e6:.1f}M records, {size:.0f} MB)")
            for run in ("first", "again"):
                got = cli_run(path, out, work / "cache")
                if got["rc"] not in (0,):
                    print(f"  CLI failed ({got['rc']}): {got['err'][-500:]}")
                    break
                print(_cli_row(f"ecoshift decode CLI process ({run} run)", records, got, anchor,
                               anchor_cpu))  # fmt: skip
            fn, ft, fc = in_process(path, db, out)
            got = {"wall": ft, "cpu": fc, "rss_mb": None}
            print(_cli_row("in process (decode_logs, no start-up)", fn, got, anchor, anchor_cpu))
            path.unlink()
        for d in (out, work / "cache"):
            if d.exists():
                shutil.rmtree(d)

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
        for suffix in () if args.skip_readers else (".blf", ".asc"):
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
