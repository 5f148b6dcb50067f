"""``ecoshift demo``: plant and controller as separate processes on one bus, then the scores.

Uses SocketCAN ``vcan0`` when it exists, else starts a python-can-remote hub on 127.0.0.1
(``-i/-c`` pick any other bus). The controller runs the shipped policy (``policies/rl_a.onnx``
by default, or ``--policy baseline``), the plant drives the cycle in lockstep (``--realtime``
for HIL timing), and the run's metrics are printed beside the in-process baseline on the same
cycle. Nothing is trained here.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from controller.bus import add_bus_arguments, socketcan_available

DEFAULT_POLICY = Path(__file__).parents[1] / "policies" / "rl_a.onnx"


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ecoshift.cli", *args]


def run_closed_loop(
    interface: str,
    channel: str,
    policy: str,
    cycle: str,
    workdir: Path,
    realtime: bool = False,
    log: Path | None = None,
    explore: bool = False,
    seed: int = 0,
    timeout_s: float = 1800.0,
) -> tuple[dict, dict, float]:
    """Run controller + plant processes to the end of ``cycle``; returns (plant, controller
    summaries, wall time)."""
    bus = ["-i", interface, "-c", str(channel)]
    ctl_json, plant_json = workdir / "controller.json", workdir / "plant.json"
    ctl_cmd = _cli(
        "controller", *bus, "--policy", policy, "--json", str(ctl_json), "--seed", str(seed)
    )
    if explore:
        ctl_cmd.append("--explore")
    plant_cmd = _cli(
        "plant",
        *bus,
        "--cycle",
        cycle,
        "--json",
        str(plant_json),
        "--wait-for-controller",
        "30",
        "--seed",
        str(seed),
    )
    if realtime:
        plant_cmd.append("--realtime")
    if log is not None:
        plant_cmd += ["--log", str(log)]
    t0 = time.monotonic()
    ctl = subprocess.Popen(ctl_cmd)
    try:
        plant = subprocess.run(plant_cmd, timeout=timeout_s)
        ctl_rc = ctl.wait(timeout=30)
    finally:
        if ctl.poll() is None:
            ctl.terminate()
            ctl.wait(10)
    wall = time.monotonic() - t0
    if plant.returncode != 0:
        raise RuntimeError(f"plant exited with {plant.returncode}")
    if ctl_rc != 0:
        raise RuntimeError(f"controller exited with {ctl_rc}")
    return json.loads(plant_json.read_text()), json.loads(ctl_json.read_text()), wall


def _row(name: str, m: dict, base: dict | None) -> str:
    gain = "" if base is None else f"{100 * (m['mpg'] / base['mpg'] - 1):+6.1f}%"
    return (
        f"{name:<28} {m['mpg']:6.2f} {gain:>7} {m['accel_rmse']:6.3f} {m['shifts']:6d} "
        f"{m['collisions']:5d} {m['fuel_kg']:7.3f}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ecoshift demo", description=__doc__.splitlines()[0])
    add_bus_arguments(p)
    p.add_argument(
        "--policy", default=None, help=f"policy file or 'baseline' (default {DEFAULT_POLICY.name})"
    )
    p.add_argument(
        "--cycle", default="ftp_hudds", help="shipped cycle name or time_s,speed_mps CSV"
    )
    p.add_argument("--realtime", action="store_true", help="plant follows the wall clock (HIL)")
    p.add_argument("--log", type=Path, help="log the whole bus (.blf/.asc/.log by suffix)")
    p.add_argument("--json", type=Path, help="write both nodes' summaries and the comparison")
    args = p.parse_args(argv)

    policy = args.policy or (str(DEFAULT_POLICY) if DEFAULT_POLICY.exists() else "baseline")
    if args.policy is None and policy == "baseline":
        print(f"note: {DEFAULT_POLICY} not found; running the baseline in the controller process")
    hub = None
    if args.interface or args.channel:
        interface, channel = args.interface or "socketcan", args.channel or "vcan0"
    elif socketcan_available("vcan0")[0]:
        interface, channel = "socketcan", "vcan0"
    else:
        from controller.hub import Hub

        hub = Hub(port=0).start()
        interface, channel = "remote", hub.url
        print(f"no vcan0 here: started a CAN hub at {hub.url}")
    print(
        f"bus {interface}:{channel}; controller policy {policy}; cycle {args.cycle}; "
        f"{'real time' if args.realtime else 'lockstep'}",
        flush=True,
    )
    try:
        with tempfile.TemporaryDirectory() as tmp:
            plant, ctl, wall = run_closed_loop(
                interface, channel, policy, args.cycle, Path(tmp), args.realtime, args.log
            )
    finally:
        if hub is not None:
            hub.stop()

    from plant_sim.evaluate import evaluate, results_to_json
    from plant_sim.params import PlantParams

    params = PlantParams()
    base = results_to_json("baseline", params, evaluate("baseline", [args.cycle], params))
    (cname,) = plant["cycles"]
    bus_m = plant["cycles"][cname]
    base_m = base["cycles"][next(iter(base["cycles"]))]
    sim_s = bus_m["duration_s"]
    print()
    head = ("run", "MPG", "vs base", "RMSE", "shifts", "coll.", "fuel kg")
    print("{:<28} {:>6} {:>7} {:>6} {:>6} {:>5} {:>7}".format(*head))
    print(_row("baseline (in process)", base_m, None))
    print(_row(f"{Path(policy).stem} over the bus", bus_m, base_m))
    lat = ctl["latency_us"]
    print()
    print(
        f"wall {wall:.1f} s for {sim_s:.0f} s of driving ({sim_s / wall:.0f}x real time); "
        f"controller modes {ctl['modes']}; cycle latency p50 {lat['p50']:.0f} us, "
        f"p99 {lat['p99']:.0f} us"
    )
    if args.json:
        args.json.write_text(
            json.dumps({"plant": plant, "controller": ctl, "baseline": base}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
