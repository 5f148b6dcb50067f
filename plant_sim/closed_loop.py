"""``ecoshift demo``: plant and controller as separate processes on one bus, then the scores.

Uses SocketCAN ``vcan0`` when it exists, else starts a python-can-remote hub on 127.0.0.1
(``-i/-c`` pick any other bus). The controller runs the shipped policy (``policies/rl_a.onnx``
by default, found wherever the command runs, or ``--policy baseline``), the plant drives the
cycle in lockstep (``--realtime`` for HIL timing), and the run's metrics are printed beside the
in-process baseline on the same cycle. Nothing is trained here.

Everything the nodes read (cycle, policy file, DBC, log suffix, a bus named by ``-i/-c``) is
checked before either starts: a bad one is one line and exit code 2. A node that fails ends
demo at once (exit code 1), after that node's own message.
Commands are authenticated (EcoAuth, ``controller.secoc``) with a key made for the run unless
``--no-auth`` (or ``--key FILE`` to use your own).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from controller.bus import add_bus_arguments, socketcan_available

DEFAULT_POLICY = "rl_a.onnx"
"""The shipped policy demo runs by default (found by :func:`controller.policy.resolve_policy_path`
wherever the command runs)."""


class DemoError(RuntimeError):
    """A node of the closed loop failed; the message says which and how (the node's own message
    has already been printed)."""


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "ecoshift.cli", *args]


def _forward(stream, hide: str) -> None:
    """Echo a child's stdout, leaving out lines naming ``hide`` (the temporary directory the
    summaries go through: its files are deleted when demo ends, so their paths mean nothing)."""
    for line in stream:
        if hide not in line:
            sys.stdout.write(line)
            sys.stdout.flush()


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


LOCKSTEP_WATCHDOG_S = 2.0
"""The controller's ``--watchdog`` in a lockstep demo: a plant that stalls for less (a loaded
host) leaves the run as it would be on an idle one; a plant that stops still hands back."""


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
    runtime: str = "onnxruntime",
    key_file: Path | None = None,
) -> tuple[dict, dict, float]:
    """Run controller + plant processes to the end of ``cycle``; returns (plant, controller
    summaries, wall time). A node that exits with an error stops the other one at once and
    raises :class:`DemoError`. With ``key_file`` both nodes authenticate commands (EcoAuth)."""
    bus = ["-i", interface, "-c", str(channel)]
    ctl_json, plant_json = workdir / "controller.json", workdir / "plant.json"
    ctl_cmd = _cli(
        "controller", *bus, "--policy", policy, "--json", str(ctl_json), "--seed", str(seed)
    )
    if explore:
        ctl_cmd.append("--explore")
    if runtime != "onnxruntime":
        ctl_cmd += ["--runtime", runtime]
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
    if key_file is not None:
        ctl_cmd += ["--key", str(key_file)]
        plant_cmd += ["--key", str(key_file)]
    if realtime:
        plant_cmd.append("--realtime")
    else:  # lockstep: a stalled plant stops simulated time; only a plant that is gone is a fault
        ctl_cmd += ["--watchdog", str(LOCKSTEP_WATCHDOG_S)]
    if log is not None:
        plant_cmd += ["--log", str(log)]
    t0 = time.monotonic()
    procs: dict[str, subprocess.Popen] = {}
    threads = []
    try:
        for name, cmd in (("controller", ctl_cmd), ("plant", plant_cmd)):
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, bufsize=1)
            procs[name] = proc
            t = threading.Thread(target=_forward, args=(proc.stdout, str(workdir)), daemon=True)
            t.start()
            threads.append(t)
        ctl, plant = procs["controller"], procs["plant"]
        plant_done_at = None
        while True:
            time.sleep(0.05)
            now = time.monotonic()
            ctl_rc, plant_rc = ctl.poll(), plant.poll()
            if plant_rc is not None and plant_rc != 0:
                raise DemoError(f"the plant exited with code {plant_rc} (its message is above)")
            if ctl_rc is not None and ctl_rc != 0:
                raise DemoError(f"the controller exited with code {ctl_rc} (its message is above)")
            if plant_rc == 0 and ctl_rc == 0:
                break
            if plant_rc == 0 and plant_done_at is None:
                plant_done_at = now
            if plant_done_at is not None and now - plant_done_at > 30:
                raise DemoError("the controller did not exit within 30 s of the plant's end")
            if now - t0 > timeout_s:
                raise DemoError(f"the closed loop did not finish within {timeout_s:.0f} s")
    finally:
        for proc in procs.values():
            _stop(proc)
        for t in threads:
            t.join(5)
    wall = time.monotonic() - t0
    return json.loads(plant_json.read_text()), json.loads(ctl_json.read_text()), wall


def _preflight(args: argparse.Namespace) -> str:
    """Validate everything the children would read before starting any of them: the cycle, the
    policy file (every check the controller makes), the DBC, the log suffix and, when ``-i/-c``
    name one, the bus. Returns the policy to run (a resolved path, or ``baseline``)."""
    import can

    from controller.codec import Codec
    from controller.policy import check_policy_file, resolve_policy_path
    from plant_sim.cycles import load_cycle

    load_cycle(args.cycle)
    if args.policy == "baseline":
        policy = "baseline"
    elif args.policy is None and not resolve_policy_path(DEFAULT_POLICY).is_file():
        print(f"note: no shipped {DEFAULT_POLICY}; running the baseline in the controller process")
        policy = "baseline"
    else:
        policy = str(check_policy_file(args.policy or DEFAULT_POLICY).resolve())
    Codec.load()
    if args.key is not None:
        from controller.secoc import load_key

        load_key(args.key)  # a bad key file is one line here, not a node failing later
    if args.log is not None:
        writers = getattr(can.io.logger, "MESSAGE_WRITERS", None)
        suffix = "".join(args.log.suffixes[-2:]) if args.log.suffix == ".gz" else args.log.suffix
        if writers is not None and suffix.removesuffix(".gz") not in writers:
            raise ValueError(
                f"--log {args.log}: python-can writes no {suffix or 'suffix-less'} log "
                f"(use one of {', '.join(sorted(writers))})"
            )
    return policy


def _row(name: str, m: dict, base: dict | None) -> str:
    gain = "" if base is None else f"{100 * (m['mpg'] / base['mpg'] - 1):+6.1f}%"
    return (
        f"{name:<28} {m['mpg']:6.2f} {gain:>7} {m['accel_rmse']:6.3f} {m['shifts']:6d} "
        f"{m['collisions']:5d} {m['fuel_kg']:7.3f}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="ecoshift demo",
        description="Closed loop: the plant and the controller as separate processes on one "
        "bus, then the run's scores beside the in-process baseline on the same cycle.",
    )
    add_bus_arguments(p)
    p.add_argument(
        "--policy",
        default=None,
        help=f"policy file or 'baseline' (default: the shipped policies/{DEFAULT_POLICY})",
    )
    p.add_argument(
        "--cycle",
        default="ftp_hudds",
        help="shipped cycle name or time_s,speed_mps CSV (default: %(default)s)",
    )
    p.add_argument("--realtime", action="store_true", help="plant follows the wall clock (HIL)")
    p.add_argument("--log", type=Path, help="log the whole bus (.blf/.asc/.log by suffix)")
    p.add_argument("--json", type=Path, help="write both nodes' summaries and the comparison")
    p.add_argument(
        "--runtime",
        choices=("onnxruntime", "c", "c-int8"),
        default="onnxruntime",
        help="what runs the actor in the controller process (docs/deploy.md)",
    )
    auth = p.add_mutually_exclusive_group()
    auth.add_argument(
        "--key", type=Path, help="command authentication key file (default: a new one per run)"
    )
    auth.add_argument(
        "--no-auth", action="store_true", help="send TSC1/XBR/TC1 unauthenticated (no EcoAuth)"
    )
    args = p.parse_args(argv)

    from controller.bus import open_bus
    from controller.policy import PolicyError
    from plant_sim.cycles import CycleError

    try:
        policy = _preflight(args)
    except (CycleError, PolicyError) as exc:
        print(f"ecoshift demo: {exc}", file=sys.stderr)
        return 2
    hub = None
    if args.interface or args.channel:
        interface, channel = args.interface or "socketcan", args.channel or "vcan0"
        open_bus(interface, channel, args.bitrate).shutdown()  # unreachable: one line, exit 2
    elif socketcan_available("vcan0")[0]:
        interface, channel = "socketcan", "vcan0"
    else:
        from controller.hub import Hub

        hub = Hub(port=0).start()
        interface, channel = "remote", hub.url
        print(f"no vcan0 here: started a CAN hub at {hub.url}")
    print(
        f"bus {interface}:{channel}; controller policy {policy} ({args.runtime}); "
        f"cycle {args.cycle}; "
        f"{'real time' if args.realtime else 'lockstep'}",
        flush=True,
    )
    try:
        with tempfile.TemporaryDirectory() as tmp:
            key = args.key
            if key is None and not args.no_auth:
                from controller.secoc import write_key_file

                key = write_key_file(Path(tmp) / "demo.key")  # authenticated by default
            plant, ctl, wall = run_closed_loop(
                interface,
                channel,
                policy,
                args.cycle,
                Path(tmp),
                args.realtime,
                args.log,
                runtime=args.runtime,
                key_file=key,
            )
    except DemoError as exc:
        print(f"ecoshift demo: {exc}", file=sys.stderr)
        return 1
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
    auth = plant["bus"].get("auth")
    if auth is not None:
        print(
            f"commands authenticated (EcoAuth): {auth['verified_groups']} groups verified, "
            f"refused {auth['refused'] or 'none'}"
        )
    else:
        print("commands NOT authenticated (--no-auth)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"plant": plant, "controller": ctl, "baseline": base}, indent=2)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
