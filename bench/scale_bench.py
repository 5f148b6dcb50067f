"""Ray speed-up for the evaluation grid and fleet decode, with 1 and 2 workers, in one run.

    python bench/scale_bench.py                   # both parts, embedded Ray with 1 then 2 CPUs
    python bench/scale_bench.py --part evaluate --masses 9070,12000,15000,18000 --cycle nycc
    python bench/scale_bench.py --part decode --files 8 --frames 300000
    python bench/scale_bench.py --address auto    # on a cluster: its CPUs instead of 1 and 2

The anchor is the serial code in this process, measured in the same run: for the grid
``plant_sim.evaluate.run_grid_serial``, for decode ``canlog.pipeline.decode_logs`` over all
files with 1 decoding thread (and, for reference, the serial CLI's default of 2 threads).
Ray timings start with Ray already up and its workers warm (numba kernels loaded), as in a long
sweep; the Ray start-up (embedded, ~5-15 s here) is printed separately, since a user running
one small command pays it once. The 2-core project machine is shared with other jobs, so
figures vary between runs: compare the ratios within one run, not across runs.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _load() -> str:
    try:
        return f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    except OSError:
        return "load average unknown"


def _row(label: str, seconds: float, anchor: float) -> str:
    return f"  {label:<44}{seconds:8.2f} s  {anchor / seconds:5.2f}x"


def _ray_sessions(args) -> list[tuple[str, dict]]:
    if args.address:
        return [("cluster", {"address": args.address})]
    return [(f"ray, {n} worker{'s' * (n > 1)}", {"num_cpus": n}) for n in (1, 2)]


def bench_evaluate(args) -> None:
    from ecoshift.scale.evaluate import run_grid_ray
    from ecoshift.scale.runtime import import_ray, start_local
    from plant_sim.evaluate import EvalSettings, plan_grid, run_grid_serial

    masses = [float(m) for m in args.masses.split(",")]
    jobs = plan_grid(["baseline"], [args.cycle], [None], masses)
    settings = EvalSettings(keep_trace=False)
    warm = plan_grid(["baseline"], ["nycc"], [None], [None])
    run_grid_serial(warm, settings)  # numba kernels loaded before the anchor is timed
    t = time.perf_counter()
    serial = run_grid_serial(jobs, settings)
    anchor = time.perf_counter() - t
    print(f"evaluate grid: baseline on {args.cycle} x {len(masses)} masses = {len(jobs)} runs")
    print(_row("serial (anchor, this process)", anchor, anchor))
    ray = import_ray(local=not args.address)
    for label, kw in _ray_sessions(args):
        t = time.perf_counter()
        if "address" in kw:
            ray.init(address=kw["address"])
        else:
            start_local(ray, kw["num_cpus"])
        startup = time.perf_counter() - t
        cpus = int(ray.cluster_resources().get("CPU", 1))
        run_grid_ray(ray, warm * cpus, settings, progress=False)  # warm every worker
        t = time.perf_counter()
        res = run_grid_ray(ray, jobs, settings, progress=False)
        dt = time.perf_counter() - t
        ray.shutdown()
        same = all(a.metrics == b.metrics for a, b in zip(serial, res))
        print(_row(f"{label} ({cpus} CPUs)", dt, anchor) +
              f"   same metrics: {same}; Ray start-up {startup:.1f} s")  # fmt: skip


def bench_decode(args) -> None:
    from canlog import pipeline, ray_decode, synth
    from canlog.sinks import MessageFilesSink
    from controller import layout
    from ecoshift.scale.runtime import import_ray, start_local

    dbc = layout.default_dbc_path()
    layouts, _ = layout.compile_database(layout.load_database(dbc), skip_unsupported=True)
    work = Path(tempfile.mkdtemp(prefix="scale_bench_", dir=args.workdir))
    try:
        paths = [
            str(synth.write_candump(work / f"truck{i}.log", layouts, args.frames, seed=i))
            for i in range(args.files)
        ]
        total = args.files * args.frames
        print(f"fleet decode: {args.files} candump logs x {args.frames:,} frames to Parquet")
        times = {}
        for threads in (1, 2):
            out = work / f"serial{threads}"
            opts = pipeline.DecodeOptions(workers=threads, progress=False)
            t = time.perf_counter()
            for p in paths:  # one output directory per file, as the dataset has them
                sink = MessageFilesSink(out / Path(p).name)
                pipeline.decode_logs([p], str(dbc), [sink], opts)
            times[threads] = time.perf_counter() - t
        anchor = times[1]
        print(
            _row("serial, 1 thread (anchor)", anchor, anchor) + f"  {total / anchor / 1e6:.2f} M/s"
        )
        print(_row("serial, 2 threads (the CLI default)", times[2], anchor))
        ray = import_ray(local=not args.address)
        opts = pipeline.DecodeOptions(progress=False)
        for label, kw in _ray_sessions(args):
            if "address" in kw:
                ray.init(address=kw["address"])
            else:
                start_local(ray, kw["num_cpus"])
            cpus = int(ray.cluster_resources().get("CPU", 1))
            warm_out = str(work / "warm")
            ray_decode.decode_ray(ray, paths[:1] * cpus, str(dbc), warm_out, "parquet", "zstd",
                                  True, opts, progress=False)  # fmt: skip
            out = str(work / f"ray{cpus}")
            t = time.perf_counter()
            s = ray_decode.decode_ray(ray, paths, str(dbc), out, "parquet", "zstd", True, opts,
                                      progress=False)  # fmt: skip
            dt = time.perf_counter() - t
            ray.shutdown()
            print(_row(f"{label} ({cpus} CPUs)", dt, anchor) + f"  frames {s.frames:,}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("evaluate", "decode", "both"), default="both")
    p.add_argument("--cycle", default="nycc", help="grid cycle (default nycc)")
    p.add_argument("--masses", default="9070,11000,13000,15000", help="grid plant masses, kg")
    p.add_argument("--files", type=int, default=8, help="fleet logs (default 8)")
    p.add_argument("--frames", type=int, default=300_000, help="frames per log (default 300k)")
    p.add_argument("--workdir", default=None, help="where the logs go (deleted afterwards)")
    p.add_argument("--address", default=None, help="Ray cluster instead of the embedded Ray")
    args = p.parse_args()
    print(f"machine: {_load()} at the start (shared: other jobs run beside this benchmark)")
    if args.part in ("evaluate", "both"):
        bench_evaluate(args)
    if args.part in ("decode", "both"):
        bench_decode(args)
    print(f"machine: {_load()} at the end")


if __name__ == "__main__":
    main()
