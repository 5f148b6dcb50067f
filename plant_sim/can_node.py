"""``ecoshift plant``: the simulated truck as a node on the CAN bus (docs/closed_loop.md).

    ecoshift plant -i remote -c ws://127.0.0.1:54701/ --cycle hudds --json out.json --log run.blf

One vehicle of :class:`plant_sim.vehicle.SingleVehiclePlant` plays the engine (0x00), the
transmission (0x03), the brakes (0x0B) and the cab (0x17). Every control period it sends the
sensor burst of the contract (CCVS1 last: the controller's trigger), takes the TSC1 / XBR / TC1
that the controller (0x27) sent for that period, and advances the physics by one period. Where
no fresh command arrived, that actuator runs the plant's own baseline (the driver's demand and
the gearbox's schedule), and the period is counted.

Two clocks:

* **lockstep** (default): as fast as the loop runs. While a controller is *present* (an
  EcoStatus seen in the last 3 periods, or one found at start-up within
  ``--wait-for-controller``) the plant waits for the period's EcoStatus ("commands complete"),
  at most ``--command-timeout`` seconds of wall time. With no controller on the bus it never
  waits. The plant counts one EcoStatus per trigger; after a timeout, or when a controller
  appears mid-run, it first waits until the bus is quiet (no EcoStatus for
  ``QUIET_S``) so that a late answer to an old trigger is not taken for this period's.
* **real time** (``--realtime``): sends at the DBC rates on the wall clock (CCVS1 and EEC3 on
  control-period ticks, see :func:`rate_ticks`) and applies the latest commands younger than
  their ``EcoTimeoutMs`` (TSC1 30 ms, XBR 60 ms, TC1 150 ms).

Same commands per period give the same trajectory in both clocks: values change only at period
boundaries, and EEC3 (whose friction torque converts TSC1 percentages, :mod:`plant_sim.frames`)
is sent on the same sim-time schedule in both.

Code: this module is the CLI; the node is :mod:`plant_sim.node_loop` (clocks, start-up,
stepping), :mod:`plant_sim.node_frames` (the frames it sends and takes),
:mod:`plant_sim.schedule` (when each frame is due) and :mod:`plant_sim.node_report` (counters,
JSON, summary). The names below are re-exported so ``plant_sim.can_node`` stays the one import.

Exit codes: 0 run completed; 1 the bus failed mid-run (one line on stderr; the log and the JSON
of what ran are still written); 2 bad arguments or no bus; 130 interrupted (also flushed).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from controller.bus import BusUnavailableError, add_bus_arguments, open_bus
from controller.j1939 import FOLDS
from plant_sim.bus_link import LogFileError, open_log_writer
from plant_sim.cycles import CycleError, load_cycle, shipped_cycle_names
from plant_sim.frames import CONTROLLER_ADDRESS, PLANT_ADDRESSES
from plant_sim.node_loop import (
    LOG_STEP_S,
    PRESENCE_PERIODS,
    QUIET_S,
    NodeConfig,
    NodeConfigError,
    PlantNode,
)
from plant_sim.node_report import (
    FRESH_TC1,
    FRESH_TSC1,
    FRESH_XBR,
    TRACE_FIELDS,
    NodeResult,
    NodeStats,
    format_summary,
    result_to_json,
)
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfileError, load_grade_profile
from plant_sim.schedule import BASE_TICK_S, EC1_PERIOD_S, EEC3_PERIOD_S, Schedule, rate_ticks

__all__ = [
    "BASE_TICK_S",
    "EC1_PERIOD_S",
    "EEC3_PERIOD_S",
    "FRESH_TC1",
    "FRESH_TSC1",
    "FRESH_XBR",
    "LOG_STEP_S",
    "PRESENCE_PERIODS",
    "QUIET_S",
    "TRACE_FIELDS",
    "NodeConfig",
    "NodeConfigError",
    "NodeResult",
    "NodeStats",
    "PlantNode",
    "Schedule",
    "build_parser",
    "format_summary",
    "main",
    "rate_ticks",
    "result_to_json",
]


# ---------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    """The ``plant`` argument parser."""
    p = argparse.ArgumentParser(
        prog="ecoshift plant",
        description="Run the simulated truck as a CAN node: send the sensor frames, apply the "
        "controller's TSC1/XBR/TC1 (docs/closed_loop.md), report the drive's metrics.",
    )
    add_bus_arguments(p)
    p.add_argument(
        "--cycle",
        default="ftp_hudds",
        metavar="NAME_OR_CSV",
        help=f"shipped cycle or a time_s,speed_mps CSV (default: ftp_hudds). "
        f"Shipped: {', '.join(shipped_cycle_names())}",
    )
    p.add_argument("--realtime", action="store_true", help="follow the wall clock (HIL)")
    p.add_argument(
        "--log", type=Path, metavar="FILE", help="log every frame (.blf/.asc/.log/... by suffix)"
    )
    p.add_argument("--json", type=Path, metavar="OUT.json", help="write the run's metrics here")
    p.add_argument("--trace", type=Path, metavar="OUT.npz", help="write the per-period trace")
    p.add_argument("--seed", type=int, default=None, help="lead randomisation seed")
    p.add_argument(
        "--randomize-lead", action="store_true", help="randomise the lead's speed every 60 s"
    )
    p.add_argument(
        "--grade", type=Path, metavar="CSV", help="road grade profile (position_m,grade_pct)"
    )
    p.add_argument(
        "--wait-for-controller",
        type=float,
        default=0.0,
        metavar="S",
        help="at start-up, wait up to S seconds for a controller to answer (default: 0)",
    )
    p.add_argument(
        "--command-timeout",
        type=float,
        default=NodeConfig.command_timeout_s,
        metavar="S",
        help="lockstep: longest wait for a period's EcoStatus (default: %(default)s s)",
    )
    p.add_argument(
        "--tsc1-fold",
        choices=sorted(FOLDS),
        default="da2018",
        help="TSC1 checksum fold (default: %(default)s)",
    )
    p.add_argument(
        "--eco-enable-after",
        type=float,
        default=1.5,
        metavar="S",
        help="sim time when the driver switches eco-assist on (default: %(default)s s)",
    )
    p.add_argument(
        "--eco-repress-after",
        type=float,
        metavar="S",
        help="driver behaviour: press the eco switch again once its lamp (EcoStatus ACTIVE) has "
        "been out S s of sim time, e.g. after a hand-back (default: press once, never again)",
    )
    p.add_argument(
        "--eco-switch-off", action="store_true", help="keep the eco-assist switch off all run"
    )
    p.add_argument(
        "--control-period",
        type=float,
        default=PlantParams().control_period_s,
        metavar="S",
        help="control period (default: %(default)s s)",
    )
    p.add_argument("--max-periods", type=int, metavar="N", help="stop after N control periods")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--key",
        type=Path,
        metavar="FILE",
        help="apply TSC1/XBR/TC1 only when their EcoAuth verifies with this key (docs/can.md)",
    )
    return p


def _write_outputs(args, result: NodeResult, control_period_s: float) -> list[str]:
    written = []
    if args.json:
        doc = result_to_json(result, control_period_s)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        written.append(str(args.json))
    if args.trace:
        args.trace.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(args.trace, **result.trace)
        written.append(str(args.trace))
    if args.log:
        written.append(str(args.log))
    return written


def _verifier(key_file: Path | None, prog: str):
    """The command verifier for ``--key``; without one, a warning (commands not authenticated)."""
    if key_file is None:
        print(
            f"{prog}: warning: no --key: TSC1/XBR/TC1 are applied unauthenticated "
            "(any node on the bus can command the truck)",
            file=sys.stderr,
        )
        return None
    from controller.secoc import Verifier, load_key

    return Verifier(load_key(key_file))


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift plant``; returns the exit code."""
    args = build_parser().parse_args(argv)
    prog = "ecoshift plant"
    try:
        config = NodeConfig(
            realtime=args.realtime,
            control_period_s=args.control_period,
            command_timeout_s=args.command_timeout,
            wait_for_controller_s=args.wait_for_controller,
            seed=args.seed,
            randomize_lead=args.randomize_lead,
            eco_enable_after_s=None if args.eco_switch_off else args.eco_enable_after,
            eco_repress_after_s=args.eco_repress_after,
            max_periods=args.max_periods,
            tsc1_fold=args.tsc1_fold,
        )
        cycle = load_cycle(args.cycle)
        grade = load_grade_profile(args.grade) if args.grade else None
        PlantParams(control_period_s=args.control_period)
        verifier = _verifier(args.key, prog)
    except (CycleError, GradeProfileError, NodeConfigError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    writer = None
    try:
        if args.log:
            writer = open_log_writer(args.log)
        port = open_bus(
            args.interface,
            args.channel,
            args.bitrate,
            # With --log the node sees everything on the bus; otherwise only frames from the
            # controller and frames claiming the plant's own addresses (both counted).
            can_filters=None
            if args.log
            else [
                {"can_id": sa, "can_mask": 0xFF, "extended": True}
                for sa in sorted({CONTROLLER_ADDRESS, *PLANT_ADDRESSES})
            ],
        )
    except LogFileError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except BusUnavailableError as exc:
        if writer is not None:
            writer.stop()
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    print(f"{prog}: bus {port.config.describe()}, cycle {cycle.name} ({cycle.duration_s:.0f} s), "
          f"{config.clock}", flush=True)  # fmt: skip
    try:
        node = PlantNode(
            port,
            cycle,
            config,
            grade=grade,
            log_writer=writer,
            progress=not args.no_progress and sys.stderr.isatty(),
            verifier=verifier,
        )
        result = node.run()
    finally:
        port.shutdown()
    print(format_summary(result))
    written = _write_outputs(args, result, config.control_period_s)
    if written:
        print(f"wrote {', '.join(written)}")
    if result.error == "interrupted":
        return 130
    if result.error is not None:
        print(
            f"{prog}: bus failed after {result.stats.periods} periods "
            f"({result.stats.sim_time_s:.1f} s simulated): {result.error}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
