"""Ray speed-up for the evaluation grid and fleet decode, with 1 and 2 workers, in one run.

    python bench/scale_bench.py                   # both parts, embedded Ray with 1 then 2 CPUs
    python bench/scale_bench.py --part evaluate --masses 9070,12000,15000,18000 --cycle nycc
    python bench/scale_bench.py --part decode --files 8 --frames 300000
    python bench/scale_bench.py --address auto    # on a cluster: its CPUs instead of 1 and 2
    python bench/scale_bench.py --part cli        # the whole `ecoshift evaluate` process:
                                                  # serial, --ray, and --ray joining a running
                                                  # Ray head (start-up included)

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
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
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


def _cli_wall(argv: list[str], env: dict | None = None) -> float:
    """Wall time of one ``ecoshift`` process, start-up included; a failure ends the bench."""
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "ecoshift.cli", *argv], capture_output=True,
                       text=True, env=env)  # fmt: skip
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"scale_bench: {' '.join(argv[:3])} ... exited {r.returncode}: "
                         f"{(r.stderr.strip().splitlines() or ['?'])[-1]}")  # fmt: skip
    return dt


def _start_head(port: int) -> subprocess.Popen:
    """A one-node Ray cluster on this machine (loopback, 2 CPUs, no dashboard), as a user's
    ``ray start --head`` gives, so ``--address`` measures joining a running cluster. ``--block``
    keeps it in the foreground of its own session: stopping it stops only what it started
    (never another Ray on this machine)."""
    head = subprocess.Popen(
        ["ray", "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
         "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"},  # loopback only
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if head.poll() is not None:
            raise SystemExit(f"scale_bench: `ray start --head` exited {head.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                time.sleep(2.0)  # the GCS listens before the raylet has registered
                return head
        time.sleep(0.2)
    _stop_head(head)
    raise SystemExit("scale_bench: the Ray head did not come up in 60 s")


def _stop_head(head: subprocess.Popen) -> None:
    try:
        os.killpg(head.pid, signal.SIGTERM)
        head.wait(30)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(head.pid, signal.SIGKILL)


def bench_cli(args) -> None:
    """The figure a user sees: the whole ``ecoshift evaluate`` process on the same grid, serial,
    with an embedded Ray (its start-up paid by the command) and joining a running head."""
    masses = args.cli_masses.split(",")
    grid = ["evaluate", "--controller", "baseline", "--cycle", args.cli_cycle]
    for m in masses:
        grid += ["--mass", m]
    work = Path(tempfile.mkdtemp(prefix="scale_bench_cli_", dir=args.workdir))
    print(f"ecoshift evaluate CLI: baseline on {args.cli_cycle} x {len(masses)} masses "
          f"= {len(masses)} runs, whole process (start-up included)")  # fmt: skip
    try:
        serial = _cli_wall([*grid, "--json", str(work / "serial.json")])
        print(_row("serial `ecoshift evaluate` (anchor)", serial, serial))
        for n in (1, 2):
            dt = _cli_wall([*grid, "--json", str(work / f"ray{n}.json"), "--ray",
                            "--num-cpus", str(n)])  # fmt: skip
            print(_row(f"--ray, embedded Ray, {n} CPU{'s' * (n > 1)}", dt, serial))
        port = 20000 + os.getpid() % 20000
        head = _start_head(port)
        try:
            env = {**os.environ, "RAY_ADDRESS": f"127.0.0.1:{port}"}
            dt = _cli_wall([*grid, "--json", str(work / "head.json"), "--ray"], env=env)
            print(_row("--ray joining a running head (2 CPUs)", dt, serial))
        finally:
            _stop_head(head)
        ref = _strip_wall(json.loads((work / "serial.json").read_text()))
        same = all(_strip_wall(json.loads((work / f"{k}.json").read_text())) == ref
                   for k in ("ray1", "ray2", "head"))  # fmt: skip
        print(f"  same JSON as the serial run (wall times aside): {same}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _strip_wall(doc):
    """The JSON without measured wall times (the only field a Ray run may change)."""
    if isinstance(doc, dict):
        return {k: _strip_wall(v) for k, v in doc.items() if k != "wall_time_s"}
    if isinstance(doc, list):
        return [_strip_wall(v) for v in doc]
    return doc


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("evaluate", "decode", "cli", "both", "all"), default="both")
    p.add_argument("--cli-cycle", default="ftp_hudds", help="CLI part: grid cycle")
    p.add_argument("--cli-masses", default="9070,10000,11000,12000,13000,14000,15000,16000",
                   help="CLI part: plant masses, kg")  # fmt: skip
    p.add_argument("--cycle", default="nycc", help="grid cycle (default nycc)")
    p.add_argument("--masses", default="9070,11000,13000,15000", help="grid plant masses, kg")
    p.add_argument("--files", type=int, default=8, help="fleet logs (default 8)")
    p.add_argument("--frames", type=int, default=300_000, help="frames per log (default 300k)")
    p.add_argument("--workdir", default=None, help="where the logs go (deleted afterwards)")
    p.add_argument("--address", default=None, help="Ray cluster instead of the embedded Ray")
    args = p.parse_args()
    print(f"machine: {_load()} at the start (shared: other jobs run beside this benchmark)")
    if args.part in ("evaluate", "both", "all"):
        bench_evaluate(args)
    if args.part in ("decode", "both", "all"):
        bench_decode(args)
    if args.part in ("cli", "all"):
        bench_cli(args)
    print(f"machine: {_load()} at the end")


if __name__ == "__main__":
    main()
