"""``ecoshift collect``: drive plant + exploring controller over the bus and keep the logs.

    ecoshift collect --policy policies/rl_a.onnx --cycle ftp_hudds --seeds 1 2 3 --out runs/logs

For every (cycle, seed) the plant node (``ecoshift plant``) and the controller
(``ecoshift controller --explore``, which then publishes the behaviour frames EcoBhvTorque /
EcoBhvGear) run as two processes on one bus in lockstep. The plant logs every frame on the bus
with python-can's writers (``--format``: ``.blf`` by default, any suffix python-can writes), with
the lead's speed randomised every 60 s by the seed (``--no-randomize-lead`` to drive the cycle
as is) and the exploration seeded by the same seed. Without ``-i/-c`` a python-can-remote hub
is started on 127.0.0.1 (``vcan0`` is used when it exists).

``DIR/manifest.json`` records what was collected: cycles, seeds, the policy and its SHA-256, and
per run the log (name, SHA-256, frames), the plant's metrics and the exact node commands. The
plant's per-period trace (``*.trace.npz``) is kept beside each log for checks
(``training/from_logs.py`` never reads it). ``--policy baseline`` runs the paper's baseline in
the controller: deterministic, so its logs carry no behaviour frames (mu unknown).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

from controller.bus import add_bus_arguments, socketcan_available

__all__ = ["CollectRun", "collect", "main"]

MANIFEST_FORMAT = "ecoshift.collect-manifest/1"


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ecoshift.cli", *args]


def _sha256(path: Path) -> str:
    from training.from_logs import sha256_of

    return sha256_of(path)


class CollectRun:
    """One (cycle, seed) drive: the two node commands and what they produced."""

    def __init__(self, cycle: str, seed: int, log: Path, workdir: Path) -> None:
        self.cycle, self.seed, self.log, self.workdir = cycle, seed, log, workdir

    def commands(
        self,
        bus: list[str],
        policy: str,
        explore: bool,
        randomize_lead: bool,
        max_periods: int | None,
    ) -> tuple[list[str], list[str]]:
        stem = self.log.name[: -len("".join(self.log.suffixes))]
        ctl = _cli("controller", *bus, "--policy", policy, "--seed", str(self.seed))
        ctl += ["--json", str(self.workdir / f"{stem}.controller.json")]
        if explore:
            ctl.append("--explore")
        plant = _cli("plant", *bus, "--cycle", self.cycle, "--seed", str(self.seed))
        plant += ["--log", str(self.log), "--json", str(self.workdir / f"{stem}.plant.json")]
        plant += ["--trace", str(self.workdir / f"{stem}.trace.npz")]
        plant += ["--wait-for-controller", "30", "--no-progress"]
        if randomize_lead:
            plant.append("--randomize-lead")
        if max_periods is not None:
            plant += ["--max-periods", str(max_periods)]
        return ctl, plant


def _run_pair(ctl_cmd: list[str], plant_cmd: list[str], timeout_s: float) -> float:
    t0 = time.monotonic()
    ctl = subprocess.Popen(ctl_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        plant = subprocess.run(plant_cmd, capture_output=True, text=True, timeout=timeout_s)
        ctl_out, _ = ctl.communicate(timeout=60)
    finally:
        if ctl.poll() is None:
            ctl.terminate()
            ctl.wait(10)
    if plant.returncode != 0:
        raise RuntimeError(
            f"plant exited with {plant.returncode}: {shlex.join(plant_cmd)}\n"
            f"{plant.stdout[-2000:]}{plant.stderr[-2000:]}"
        )
    if ctl.returncode != 0:
        raise RuntimeError(
            f"controller exited with {ctl.returncode}: {shlex.join(ctl_cmd)}\n{ctl_out[-2000:]}"
        )
    return time.monotonic() - t0


def _frame_count(log: Path) -> int:
    """Frames in a log, read back with python-can's reader (what a user would count)."""
    import can

    with can.LogReader(str(log)) as reader:
        return sum(1 for _ in reader)


def collect_one(
    cycle: str,
    seed: int,
    out: Path,
    bus: list[str],
    policy: str,
    fmt: str,
    explore: bool,
    randomize_lead: bool,
    max_periods: int | None,
    timeout_s: float,
) -> dict:
    """One (cycle, seed) drive on ``bus``: both nodes to completion; the manifest's run record."""
    name = Path(cycle).stem if cycle.endswith(".csv") else cycle
    log = out / f"{name}_s{seed}{fmt}"
    run = CollectRun(cycle, seed, log, out)
    ctl_cmd, plant_cmd = run.commands(bus, policy, explore, randomize_lead, max_periods)
    wall = _run_pair(ctl_cmd, plant_cmd, timeout_s)
    stem = log.name[: -len("".join(log.suffixes))]
    plant_json = json.loads((out / f"{stem}.plant.json").read_text())
    ctl_json = json.loads((out / f"{stem}.controller.json").read_text())
    metrics = next(iter(plant_json["cycles"].values()))
    return {
        "cycle": cycle,
        "seed": seed,
        "log": log.name,
        "log_sha256": _sha256(log),
        "frames": _frame_count(log),
        "trace": f"{stem}.trace.npz",
        "metrics": metrics,
        "controller_modes": ctl_json.get("modes", {}),
        "controller_cycles": ctl_json.get("cycles"),
        "wall_time_s": wall,
        "commands": {"controller": shlex.join(ctl_cmd), "plant": shlex.join(plant_cmd)},
    }


def collect(
    policy: str,
    cycles: list[str],
    seeds: list[int],
    out: Path,
    interface: str,
    channel: str,
    fmt: str = ".blf",
    explore: bool = True,
    randomize_lead: bool = True,
    max_periods: int | None = None,
    progress: bool = True,
    command: str = "",
    timeout_s: float = 3600.0,
    runner=None,
) -> dict:
    """Run every (cycle, seed) and write ``out/manifest.json``; returns the manifest.

    ``runner(jobs, out, settings) -> runs`` replaces the serial loop (``collect --ray`` runs
    each pair on its own hub as a Ray task, :mod:`ecoshift.scale.collect`); it must return
    :func:`collect_one`'s records in ``jobs`` order."""
    from tqdm import tqdm

    if not fmt.startswith("."):
        fmt = "." + fmt
    policy = check_inputs(policy, cycles)
    out.mkdir(parents=True, exist_ok=True)
    policy_sha = None if policy == "baseline" else _sha256(Path(policy))
    bus = ["-i", interface, "-c", str(channel)]
    jobs = [(c, s) for c in cycles for s in seeds]
    if runner is None:
        runs = []
        bar = tqdm(jobs, desc="collect", unit="run", disable=not progress)
        for cycle, seed in bar:
            bar.set_postfix(cycle=cycle, seed=seed)
            runs.append(
                collect_one(
                    cycle, seed, out, bus, policy, fmt, explore, randomize_lead, max_periods,
                    timeout_s,
                )
            )  # fmt: skip
        bar.close()
    else:
        settings = (policy, fmt, explore, randomize_lead, max_periods, timeout_s)
        runs = runner(jobs, out, settings)
    manifest = {
        "format": MANIFEST_FORMAT,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command,
        "policy": policy,
        "policy_sha256": policy_sha,
        "explore": explore and policy != "baseline",
        "randomize_lead": randomize_lead,
        "cycles": cycles,
        "seeds": seeds,
        "bus": {"interface": interface, "channel": str(channel)},
        "log_format": fmt,
        "frames": sum(r["frames"] for r in runs),
        "runs": runs,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift collect", description=__doc__.splitlines()[0].replace("``", "")
    )
    add_bus_arguments(p)
    p.add_argument("--policy", required=True, help="policy file P.onnx or 'baseline'")
    p.add_argument(
        "--cycle", action="append", default=None, help="shipped cycle or CSV (repeatable)"
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds (lead + exploration)")
    p.add_argument("--out", type=Path, required=True, help="directory for logs and manifest")
    p.add_argument(
        "--format", default=".blf", help="log suffix python-can writes (.blf, .asc, .log, ...)"
    )
    p.add_argument("--no-explore", action="store_true", help="deterministic controller")
    p.add_argument("--no-randomize-lead", action="store_true", help="drive the cycle as is")
    p.add_argument("--max-periods", type=int, help="stop each drive after N control periods")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("Ray (pip install -e '.[scale]'; docs/scale.md)")
    g.add_argument(
        "--ray",
        action="store_true",
        help="run the (cycle, seed) pairs in parallel as Ray tasks, each on its own hub",
    )
    g.add_argument(
        "--address",
        default=None,
        help="Ray cluster to join; default: $RAY_ADDRESS, else an embedded Ray on 127.0.0.1",
    )
    g.add_argument("--num-cpus", type=int, default=None, metavar="N", help="embedded Ray's CPUs")
    return p


def check_inputs(policy: str, cycles: list[str]) -> str:
    """Fail before any bus or process starts: the policy file gets every check the controller
    makes, each cycle is loaded (errors name the file and line). Returns the policy to run."""
    from plant_sim.cycles import load_cycle

    if policy != "baseline":
        from controller.policy import check_policy_file

        policy = str(check_policy_file(policy))
    for c in cycles:
        load_cycle(c)
    return policy


def open_collect_bus(interface: str | None, channel: str | None):
    """(interface, channel, hub or None): the given bus, vcan0, or a hub we start."""
    if interface or channel:
        from controller.bus import open_bus

        interface, channel = interface or "socketcan", channel or "vcan0"
        open_bus(interface, channel).shutdown()  # unreachable: one line before any node starts
        return interface, channel, None
    if socketcan_available("vcan0")[0]:
        return "socketcan", "vcan0", None
    from controller.hub import Hub

    hub = Hub(port=0).start()
    return "remote", hub.url, hub


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    cycles = args.cycle or ["ftp_hudds"]
    try:
        check_inputs(args.policy, cycles)
    except (FileNotFoundError, RuntimeError, ValueError) as exc:
        print(f"ecoshift collect: error: {exc}", file=sys.stderr)
        return 2
    runner = None
    if args.ray:
        if args.interface or args.channel:
            print("ecoshift collect: --ray runs every pair on its own hub; -i/-c are for the "
                  "serial collect", file=sys.stderr)  # fmt: skip
            return 2
        from ecoshift.scale.collect import BUS_LABEL, ray_runner

        interface, channel, hub = "remote", BUS_LABEL, None
        runner = ray_runner(args.address, args.num_cpus, progress=not args.no_progress)
    else:
        interface, channel, hub = open_collect_bus(args.interface, args.channel)
    if hub is not None:
        print(f"no vcan0 here: started a CAN hub at {hub.url}", flush=True)
    try:
        manifest = collect(
            args.policy,
            cycles,
            args.seeds,
            args.out,
            interface,
            channel,
            fmt=args.format,
            explore=not args.no_explore,
            randomize_lead=not args.no_randomize_lead,
            max_periods=args.max_periods,
            progress=not args.no_progress,
            command=shlex.join(["ecoshift", "collect", *argv]),
            runner=runner,
        )
    except (FileNotFoundError, RuntimeError, ValueError) as exc:
        print(f"ecoshift collect: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if hub is not None:
            hub.stop()
    for r in manifest["runs"]:
        m = r["metrics"]
        print(
            f"{r['log']}: {r['frames']} frames, MPG {m['mpg']:.2f}, RMSE {m['accel_rmse']:.3f}, "
            f"collisions {m['collisions']}, {r['wall_time_s']:.1f} s"
        )
    print(f"wrote {args.out / 'manifest.json'} ({manifest['frames']} frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
