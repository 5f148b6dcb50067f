"""Plant CAN node speed: a lockstep run of ``ftp_hudds`` over a hub, as a real-time factor.

    python bench/plant_can_bench.py                    # ftp_hudds (~2 min on 2 cores)
    python bench/plant_can_bench.py --cycle hudds      # shorter
    python bench/plant_can_bench.py --log blf          # also log every frame (.blf)
    python bench/plant_can_bench.py --json out.json    # also write the figures
    python bench/plant_can_bench.py --stock-hub        # python-can-remote's own server

Runs, in one session, on one ``ecoshift hub`` process (python-can-remote on 127.0.0.1):

* **anchor**: the same cycle in process (``evaluate --controller baseline``), no bus: what the
  physics and the baseline cost on this machine right now;
* **plant alone**: ``python -m plant_sim.can_node`` in lockstep with the plant's own baseline
  (no controller on the bus: the node never waits). Target (issue 3): >= 50x real time;
* **plant + echo controller**: a minimal controller process
  (``plant_sim.scripted_controller --script echo``) answers every trigger with TSC1 / TC1 /
  EcoStatus, so the plant waits for every period's EcoStatus as in the closed loop; the plant
  still runs its baseline (the echo never overrides), so the metrics must equal the anchor's;
* **plant + real controller**: ``ecoshift controller --policy baseline`` (or ``--policy P.onnx
  --runtime c|onnxruntime``), the HIL regression set-up. Target (issue 13): >= 50x real time.
  ``--profile`` runs that controller under cProfile and prints where its time per control
  period goes: bus receive (websocket), decode, readings, policy, supervisor, encode, send.

The real-time factor is simulated time over the node's loop wall time (start-up and imports
excluded), as the node reports it in its JSON. The ratio against the anchor shows what the bus
costs; when the machine is loaded all three figures drop together.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from plant_sim.evaluate import evaluate  # noqa: E402
from plant_sim.params import PlantParams  # noqa: E402

TARGET_RTF = 50.0


def _env() -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}


def start_hub(stock: bool = False) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "ecoshift.cli", "hub", "--port", "0"]
    proc = subprocess.Popen(
        [*cmd, "--stock"] if stock else cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=_env(),
    )
    line = proc.stdout.readline()
    if not line.startswith("hub listening on "):
        proc.kill()
        raise SystemExit(f"hub did not start: {line!r}")
    return proc, line.split("hub listening on ", 1)[1].strip()


def run_plant(url: str, cycle: str, out: Path, *extra: str) -> dict:
    cmd = [sys.executable, "-m", "plant_sim.can_node", "-i", "remote", "-c", url]
    cmd += ["--cycle", cycle, "--json", str(out), "--no-progress", *extra]
    r = subprocess.run(cmd, capture_output=True, text=True, env=_env())
    if r.returncode != 0:
        raise SystemExit(f"plant node failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return json.loads(out.read_text())


PROFILE_GROUPS = (
    ("bus receive (python-can-remote websocket)", "controller/bus.py", "recv"),
    ("bus send", "controller/bus.py", "send"),
    ("decode (BusInputs.ingest)", "controller/run.py", "ingest"),
    ("readings (BusInputs.readings)", "controller/run.py", "readings"),
    ("pipeline: observation", "controller/pipeline.py", "observe"),
    ("pipeline: policy + actuation split", "controller/pipeline.py", "propose"),
    ("pipeline: supervisor", "controller/supervisor.py", "step"),
    ("encode (CommandEncoder)", "controller/run.py", "_commands"),
    ("control cycle total (run_cycle)", "controller/run.py", "run_cycle"),
    ("controller loop total", "controller/run.py", "loop"),
)


def profile_summary(prof_path: Path, periods: int) -> str:
    """Cumulative time per group, per control period, from the controller's cProfile dump."""
    import pstats

    st = pstats.Stats(str(prof_path)).stats  # {(file, line, func): (cc, nc, tt, ct, callers)}
    lines = [f"controller profile (cProfile, {periods} periods; its overhead inflates all rows):"]
    for label, file_end, func in PROFILE_GROUPS:
        ct = sum(v[3] for (f, _ln, fn), v in st.items() if f.endswith(file_end) and fn == func)
        lines.append(f"  {label:<44} {ct / max(periods, 1) * 1e6:9.1f} us/period")
    return "\n".join(lines)


def run_real(url: str, args, tmp: Path) -> tuple[dict, str]:
    """Plant + the real controller process in lockstep; returns (plant JSON, profile text)."""
    prof = tmp / "controller.prof"
    pre = [sys.executable, "-m", "cProfile", "-o", str(prof)] if args.profile else [sys.executable]
    cmd = [*pre, "-m", "ecoshift.cli", "controller", "-i", "remote", "-c", url,
           "--policy", args.policy, "--idle-exit", "10"]  # fmt: skip
    if args.policy != "baseline":
        cmd += ["--runtime", args.runtime]
    cmd += ["--json", str(tmp / "controller.json")]
    ctl = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=_env())  # fmt: skip
    try:
        doc = run_plant(url, args.cycle, tmp / "real.json", "--wait-for-controller", "60")
        out, err = ctl.communicate(timeout=120)
    finally:
        if ctl.poll() is None:
            ctl.kill()
    if ctl.returncode != 0:
        raise SystemExit(f"controller failed ({ctl.returncode}):\n{out}\n{err}")
    text = period_breakdown(doc, json.loads((tmp / "controller.json").read_text()))
    if args.profile:
        text += "\n" + profile_summary(prof, doc["bus"]["periods"])
    return doc, text


def period_breakdown(plant: dict, ctl: dict) -> str:
    """Where one lockstep period's wall time goes, from the two nodes' own clocks (no profiler).

    The plant measures its wait (burst sent -> EcoStatus received); the controller measures
    each cycle (trigger received -> EcoStatus sent) and its CPU in it. The rest of the wait is
    the trip through the hub both ways, including the controller's receive and decode of the
    burst (it arrives in one read, before the trigger is handled)."""
    bus = plant["bus"]
    n = max(bus["periods"], 1)
    period = bus["wall_time_s"] / n * 1e3
    wait = bus["wait_time_s"] / n * 1e3
    # p50, not the mean: start-up cycles (repeated t = 0 bursts) and stalls skew the mean
    cycle = ctl["latency_us"]["p50"] / 1e3
    cpu = ctl["cpu_us"]["p50"] / 1e3
    rows = [
        ("plant: physics + driver, encode + send burst, trace", period - wait),
        ("hub both ways + controller receive/decode", wait - cycle),
        ("controller cycle (trigger -> EcoStatus sent), p50", cycle),
        ("  of which the controller's own CPU, p50", cpu),
        ("period", period),
    ]
    lines = ["lockstep period, plant + real controller (mean wall ms per period):"]
    lines += [f"  {label:<52} {ms:7.3f}" for label, ms in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycle", default="ftp_hudds")
    p.add_argument("--log", metavar="SUFFIX", help="also log every frame, e.g. blf or asc")
    p.add_argument("--json", type=Path, help="write the figures here")
    p.add_argument(
        "--policy", default="baseline", help="real controller's policy (default: baseline)"
    )
    p.add_argument(
        "--runtime", default="onnxruntime", choices=("onnxruntime", "c", "c-int8"),
        help="real controller's actor runtime for a policy file",
    )  # fmt: skip
    p.add_argument("--profile", action="store_true", help="profile the real controller (cProfile)")
    p.add_argument(
        "--stock-hub", action="store_true",
        help="python-can-remote's own server instead of the hub's relay (before/after)",
    )  # fmt: skip
    p.add_argument("--no-real", action="store_true", help="skip the real-controller run")
    args = p.parse_args(argv)

    t = time.perf_counter()
    (anchor,) = evaluate("baseline", [args.cycle], PlantParams())
    anchor_wall = time.perf_counter() - t
    sim_s = anchor.metrics.duration_s
    rows = [("anchor: in process, no bus", sim_s, anchor_wall, anchor.metrics)]

    hub, url = start_hub(args.stock_hub)
    tmp = Path(tempfile.mkdtemp(prefix="plant_can_bench_"))
    try:
        extra = ["--log", str(tmp / f"alone.{args.log}")] if args.log else []
        alone = run_plant(url, args.cycle, tmp / "alone.json", *extra)
        echo = subprocess.Popen(
            [sys.executable, "-m", "plant_sim.scripted_controller", "-i", "remote", "-c", url,
             "--script", "echo", "--idle-exit", "2"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
        )  # fmt: skip
        if echo.stdout.readline().strip() != "ready":
            raise SystemExit(f"echo controller did not start: {echo.stderr.read()}")
        extra = ["--log", str(tmp / f"echo.{args.log}")] if args.log else []
        with_echo = run_plant(
            url, args.cycle, tmp / "echo.json", "--wait-for-controller", "30", *extra
        )
        echo.communicate(timeout=60)
        real = None if args.no_real else run_real(url, args, tmp)
    finally:
        hub.terminate()
        hub.wait(10)

    runs = [("plant alone (own baseline)", alone), ("plant + echo controller", with_echo)]
    if real is not None:
        runs.append((f"plant + controller ({Path(args.policy).stem}, {args.runtime})", real[0]))
    for label, doc in runs:
        bus = doc["bus"]
        (entry,) = doc["cycles"].values()
        rows.append((label, bus["sim_time_s"], bus["wall_time_s"], entry))

    print(f"cycle {args.cycle}: {sim_s:.0f} s simulated, {round(sim_s / 0.1)} control periods;"
          f" {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs"
          + (f", logging .{args.log}" if args.log else ""))  # fmt: skip
    print(f"{'run':<30} {'wall s':>8} {'x real time':>12} {'vs anchor':>10} {'MPG':>7}")
    figures = {}
    for label, sim, wall, m in rows:
        rtf = sim / wall
        mpg = m.mpg if hasattr(m, "mpg") else m["mpg"]
        print(f"{label:<30} {wall:8.2f} {rtf:12.1f} {rtf / (sim_s / anchor_wall):10.3f} {mpg:7.3f}")
        figures[label] = {"wall_s": wall, "real_time_factor": rtf}
    rtf_alone = alone["bus"]["real_time_factor"]
    wait = with_echo["bus"]["wait_time_s"] / with_echo["bus"]["periods"] * 1e3
    print(f"echo round trip (burst sent -> EcoStatus received): {wait:.2f} ms per period")
    ok = rtf_alone >= TARGET_RTF
    print(f"target: plant alone >= {TARGET_RTF:.0f}x real time: {rtf_alone:.1f}x "
          f"{'PASS' if ok else 'FAIL'}")  # fmt: skip
    same = (
        abs(with_echo["cycles"][args.cycle]["mpg"] - anchor.metrics.mpg)
        <= 1e-9 * anchor.metrics.mpg
    )
    print(f"echo run metrics equal the anchor's: {same}")
    if real is not None:
        rtf_real = real[0]["bus"]["real_time_factor"]
        print(
            f"target: plant + real controller >= {TARGET_RTF:.0f}x real time: {rtf_real:.1f}x "
            f"{'PASS' if rtf_real >= TARGET_RTF else 'FAIL'}"
        )
        if real[1]:
            print(real[1])
    if args.json:
        args.json.write_text(
            json.dumps(
                {"cycle": args.cycle, "figures": figures, "target_rtf": TARGET_RTF}, indent=2
            )
        )
    return 0 if ok and same else 1


if __name__ == "__main__":
    raise SystemExit(main())
