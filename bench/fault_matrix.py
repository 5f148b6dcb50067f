"""The full fault matrix: every fault type at 3 intensities and the process restarts, each row a
lockstep run of plant and controller processes through ``ecoshift faultbus``.

    python bench/fault_matrix.py --cycle ftp_hudds --out runs/fault_matrix
    python bench/fault_matrix.py --cycle hudds --rows drop,outage   # a subset

Writes ``OUT/table.md`` (the table in docs/reliability.md), ``OUT/results.json`` and one
directory per row with the nodes' summaries, the relay's counts and its fault log. Exit code 1
when a row breaks a target (not completed, a collision, a command out of envelope, a corrupted
command accepted by the plant).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm

from controller.secoc import write_key_file
from plant_sim.fault_matrix import (
    MatrixConfig,
    format_table,
    run_row,
    standard_rows,
)


def write_short60(path: Path) -> Path:
    """The tests' 60 s cycle: 5 s idle, 20 s to 14 m/s, 15 s cruise, 15 s braking, 5 s idle."""
    rows = ["time_s,speed_mps"]
    for t in range(61):
        v = (
            0.0
            if t < 5
            else 14 * (t - 5) / 20
            if t < 25
            else 14.0
            if t < 40
            else 14 * (55 - t) / 15
        )
        rows.append(f"{t},{max(v, 0.0):.6f}")
    path.write_text("\n".join(rows) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--cycle",
        default="ftp_hudds",
        help="drive cycle, or 'short60' (the tests' 60 s trapezoid) (default %(default)s)",
    )
    p.add_argument(
        "--onset-ms",
        type=int,
        default=10000,
        help="outage/babble: first burst this long into the drive (wall ms; default 10000)",
    )
    p.add_argument("--policy", default="baseline", help="controller policy (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("runs/fault_matrix"))
    p.add_argument("--rows", help="comma-separated substrings: run only matching rows")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--key", type=Path, help="command authentication key (default: a new one)")
    p.add_argument("--no-auth", action="store_true", help="commands unauthenticated (no EcoAuth)")
    p.add_argument(
        "--command-timeout",
        type=float,
        default=0.1,
        help="the plant's lockstep wait for EcoStatus (s; default %(default)s): a lost "
        "EcoStatus costs this much wall time, an answer later than this is a lost command",
    )
    p.add_argument(
        "--eco-repress-after",
        type=float,
        default=5.0,
        help="driver re-presses the eco switch this long (sim s) after its lamp went out; "
        "0: never (one press at 1.5 s) (default %(default)s)",
    )
    p.add_argument(
        "--before-row",
        metavar="SHELL",
        help="a shell command run (and waited for) before each row, e.g. to hold the matrix "
        "while another timing-sensitive run uses the host",
    )
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.cycle == "short60":
        args.cycle = str(write_short60(args.out / "short60.csv"))
    rows = standard_rows(onset_ms=args.onset_ms)
    if args.rows:
        wanted = [w.strip() for w in args.rows.split(",")]
        rows = [r for r in rows if r.name == "fault-free" or any(w in r.name for w in wanted)]
    key = args.key
    if key is None and not args.no_auth:
        key = args.out / "bus.key"
        if not key.exists():
            write_key_file(key)
    cfg = MatrixConfig(
        cycle=args.cycle,
        policy=args.policy,
        seed=args.seed,
        key_file=key,
        command_timeout_s=args.command_timeout,
        eco_repress_after_s=args.eco_repress_after or None,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.monotonic()
    for row in tqdm(rows, desc="fault matrix", unit="row"):
        if args.before_row:
            subprocess.run(args.before_row, shell=True, check=False)
        slug = re.sub(r"[^a-z0-9]+", "_", row.name.lower()).strip("_")
        r = run_row(row, cfg, args.out / slug)
        results.append(r)
        tqdm.write(
            f"{row.name}: completed={r.completed} collisions={r.collisions} "
            f"envelope={r.out_of_envelope} corrupted={r.corrupted_accepted} "
            f"ACTIVE={r.active_frac:.1%} mpg={r.mpg} ({r.wall_s:.0f} s) {'; '.join(r.notes)}"
        )
        (args.out / "results.json").write_text(
            json.dumps([x.as_dict() for x in results], indent=2, default=str)
        )
    ref = next((r for r in results if r.name == "fault-free"), None)
    table = format_table(results, ref)
    cmd = "python bench/fault_matrix.py " + " ".join(argv if argv is not None else sys.argv[1:])
    (args.out / "table.md").write_text(
        f"Cycle {args.cycle}, policy {args.policy}, seed {args.seed}, "
        f"plant command timeout {args.command_timeout:g} s, eco re-press "
        f"{f'{args.eco_repress_after:g} s' if args.eco_repress_after else 'off'}, "
        f"commands {'authenticated' if key else 'NOT authenticated'}, "
        f"{time.monotonic() - t0:.0f} s wall.\n`{cmd}`\n\n{table}\n"
    )
    print(table)
    bad = [
        r.name
        for r in results
        if not r.completed
        or r.collisions
        or r.out_of_envelope
        or r.corrupted_accepted
        or any("wrote no summary" in n for n in r.notes)  # its envelope count is unknown
        or any("received no frame" in n for n in r.notes)  # the row did not test anything
    ]
    if bad:
        print(f"rows breaking a target: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
