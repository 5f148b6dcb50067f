"""``ecoshift sweep``: many ``ecoshift train`` runs as Ray tasks, resumable, with a results table.

    ecoshift sweep --config sweep.toml --out runs/sweep1
    ecoshift sweep --set cycles=10 --grid seed=1,2,3 --grid reward=A,B --out runs/sweep2
    ecoshift sweep --out runs/sweep1 --resume          # after a stop, or to retry failures

Every trial (see :mod:`ecoshift.scale.sweep_config`) is one ``ecoshift train`` process in its
own run directory ``OUT/trials/<name>/`` (checkpoints, curves, ``train.log``; its console
output in ``OUT/trials/<name>.log``), run by a Ray task that holds ``--cpus-per-trial`` CPUs and
gives train as many ``--threads``. The trainer is used as a black box through its command
line, so a sweep trains exactly what ``ecoshift train`` with the same flags trains.

Failures are never lost: a trial whose process exits non-zero is retried ``--retries`` times
(resuming from its ``last.pt`` when it got that far), then recorded as failed with its exit
code and the last lines it printed, and the other trials go on; a worker that dies is
resubmitted by Ray. ``OUT/sweep.json`` holds the plan and each trial's outcome as it arrives,
so ``--resume`` runs only what has not finished (a started trial continues from ``last.pt``).
At the end ``OUT/results.csv`` / ``results.md`` list every trial's best evaluation and
``OUT/pareto.png`` plots MPG gain against acceleration RMSE over all trials. Exit code 0 when
every trial finished, 1 when some failed (they are in the table), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from ecoshift.scale.sweep_config import SweepConfigError, Trial, build_trials, load_file

FORMAT = "ecoshift.sweep/1"
TAIL_CHARS = 1500


def train_command(trial: Trial, trial_dir: Path, threads: int) -> list[str]:
    """The ``ecoshift train`` process of one trial: ``--resume`` when it has a ``last.pt``,
    ``--overwrite`` when an earlier attempt left files but no checkpoint (train refuses a
    fresh run in a non-empty directory; the files are the trial's own)."""
    cmd = [sys.executable, "-m", "ecoshift.cli", "train", *trial.train_argv()]
    cmd += ["--out", str(trial_dir), "--threads", str(threads), "--no-progress"]
    if (trial_dir / "last.pt").is_file():
        cmd.append("--resume")
    elif trial_dir.is_dir() and any(trial_dir.iterdir()):
        cmd.append("--overwrite")
    return cmd


def trial_log(trial_dir: Path) -> Path:
    """The trial's console output, beside its run directory (train wants the directory its own)."""
    return trial_dir.with_name(trial_dir.name + ".log")


def run_trial(trial: Trial, trial_dir: str, threads: int, retries: int, timeout_s: float) -> dict:
    """One trial to completion or to its last failed attempt (runs inside a Ray task).

    Never raises for a failing trainer: the outcome (status, exit code, tail of its output,
    attempts, wall time) is the return value, so one bad trial cannot take the sweep down.
    """
    out = Path(trial_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    log = trial_log(out)
    start = time.perf_counter()
    result: dict[str, Any] = {"status": "failed", "attempts": 0}
    for attempt in range(1, retries + 2):
        cmd = train_command(trial, out, threads)
        result["attempts"] = attempt
        result["command"] = shlex.join(cmd)
        with open(log, "a", encoding="utf-8") as fh:
            fh.write(f"=== attempt {attempt}: {shlex.join(cmd)}\n")
            fh.flush()
            offset = fh.tell()
            try:
                proc = subprocess.run(
                    cmd,
                    stdout=fh,
                    stderr=subprocess.STDOUT,
                    timeout=timeout_s,
                    env={**os.environ, "OMP_NUM_THREADS": str(threads)},
                    check=False,
                )
                code = proc.returncode
            except subprocess.TimeoutExpired:
                code = None
        result["returncode"] = code
        if code == 0:
            result["status"] = "ok"
            result.pop("error", None)
            result.pop("output_tail", None)
            break
        with open(log, encoding="utf-8", errors="replace") as fh:
            fh.seek(offset)
            text = fh.read().strip()
        why = f"timed out after {timeout_s:g} s" if code is None else f"exit code {code}"
        last = text.splitlines()[-1] if text else "(no output)"
        result["error"] = f"{why}: {last}"
        result["output_tail"] = text[-TAIL_CHARS:]
    result["wall_time_s"] = time.perf_counter() - start
    return result


def check_trial_flags(trials: list[Trial]) -> None:
    """Parse every trial's flags with ``ecoshift train``'s own parser before anything runs."""
    import contextlib
    import io

    from training.train import build_parser

    parser = build_parser()
    for t in trials:
        argv = [*t.train_argv(), "--out", "x"]
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                parser.parse_args(argv)
        except SystemExit:
            msg = err.getvalue().strip().splitlines()
            raise SweepConfigError(
                f"trial {t.name}: ecoshift train rejects {shlex.join(argv[:-2])}: "
                f"{msg[-1] if msg else 'bad flags'}"
            ) from None


def _load_state(path: Path) -> dict:
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise SweepConfigError(f"{path}: cannot read the sweep state ({exc})") from None
    if state.get("format") != FORMAT:
        raise SweepConfigError(f"{path}: not an ecoshift sweep state ({FORMAT})")
    return state


def _save_state(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(state, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)


def plan(args: argparse.Namespace, argv: list[str]) -> tuple[dict, list[Trial]]:
    """The sweep state to run: new, or the saved one (``--resume``, plus new trials)."""
    out: Path = args.out
    state_path = out / "sweep.json"
    doc = load_file(args.config) if args.config else None
    given = bool(doc or args.set or args.grid)
    if args.resume:
        if not state_path.is_file():
            raise SweepConfigError(f"--resume: {state_path} does not exist")
        state = _load_state(state_path)
        trials = [Trial(t["name"], t["flags"]) for t in state["trials"]]
        if given:  # an edited sweep: keep the finished trials, add the new ones
            known = {t.name for t in trials}
            new = [t for t in build_trials(doc, args.set, args.grid, str(args.config or "flags"))]
            trials += [t for t in new if t.name not in known]
    else:
        if state_path.exists():
            raise SweepConfigError(
                f"{state_path} exists: --resume continues that sweep; use another --out for "
                "a new one (nothing is overwritten)"
            )
        trials = build_trials(doc, args.set, args.grid, str(args.config or "flags"))
        state = {"format": FORMAT, "results": {}}
    check_trial_flags(trials)
    state["command"] = shlex.join(["ecoshift", "sweep", *argv])
    state["trials"] = [{"name": t.name, "flags": t.flags} for t in trials]
    return state, trials


def run_sweep(ray, state: dict, trials: list[Trial], args: argparse.Namespace) -> dict:
    """Submit the unfinished trials, record each outcome as it arrives; returns the results."""
    from tqdm import tqdm

    out: Path = args.out
    state_path = out / "sweep.json"
    cpus = int(ray.cluster_resources().get("CPU", 0))
    if args.cpus_per_trial > cpus:
        raise SweepConfigError(
            f"--cpus-per-trial {args.cpus_per_trial}: this Ray has {cpus} CPUs in total, "
            "so no trial could start"
        )
    results: dict[str, dict] = state.setdefault("results", {})
    todo = [t for t in trials if results.get(t.name, {}).get("status") != "ok"]
    task = ray.remote(num_cpus=args.cpus_per_trial, max_retries=2)(run_trial)
    refs = {
        task.remote(
            t, str(out / "trials" / t.name), args.cpus_per_trial, args.retries, args.timeout
        ): t
        for t in todo
    }
    for t in todo:
        results[t.name] = {"status": "running"}
    _save_state(state_path, state)
    failed = 0
    bar = tqdm(total=len(trials), initial=len(trials) - len(todo), desc="sweep", unit="trial",
               disable=args.no_progress)  # fmt: skip
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            trial = refs[ref]
            try:
                res = ray.get(ref)
            except Exception as exc:  # the task itself died (worker lost) after Ray's retries
                res = {"status": "failed", "error": f"Ray task failed: {exc}"[-TAIL_CHARS:]}
            results[trial.name] = res
            failed += res["status"] != "ok"
            _save_state(state_path, state)
            bar.update(1)
            bar.set_postfix(failed=failed)
            if res["status"] != "ok":
                print(f"trial {trial.name} failed: {res.get('error')}", file=sys.stderr, flush=True)
    bar.close()
    return results


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift sweep",
        description="Train a grid or list of configs (seeds, reward sets, cycle mixes, learner "
        "options), one 'ecoshift train' run per trial as Ray tasks; results table and "
        "Pareto figure at the end. File format: ecoshift/scale/sweep_config.py, docs/scale.md.",
    )
    p.add_argument("--config", type=Path, metavar="SWEEP.toml|yaml", help="sweep file")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="train flag for all"
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2",
        help="train flag to sweep over (cartesian product with the other --grid flags)",
    )
    p.add_argument("--out", type=Path, required=True, help="sweep directory")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    p.add_argument(
        "--cpus-per-trial", type=int, default=1, metavar="N", help="CPUs (= train --threads)"
    )
    p.add_argument("--retries", type=int, default=1, help="re-runs of a failed trial (default 1)")
    p.add_argument(
        "--timeout", type=float, default=24 * 3600.0, metavar="S", help="per attempt (24 h)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("Ray (pip install -e '.[scale]'; docs/scale.md)")
    g.add_argument(
        "--address",
        default=None,
        help="Ray cluster to join; default: $RAY_ADDRESS, else an embedded Ray on 127.0.0.1",
    )
    g.add_argument("--num-cpus", type=int, default=None, metavar="N", help="embedded Ray's CPUs")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift sweep``."""
    from ecoshift.scale.runtime import ray_session
    from ecoshift.scale.sweep_report import plot_pareto, trial_rows, write_tables

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        if args.cpus_per_trial < 1 or args.retries < 0:
            raise SweepConfigError("--cpus-per-trial must be >= 1 and --retries >= 0")
        args.out.mkdir(parents=True, exist_ok=True)
        state, trials = plan(args, argv)
        with ray_session(args.address, args.num_cpus) as ray:
            results = run_sweep(ray, state, trials, args)
    except (SweepConfigError, ValueError, RuntimeError) as exc:
        print(f"ecoshift sweep: {exc}", file=sys.stderr)
        return 2
    rows = trial_rows(state["trials"], results, args.out)
    csv_path, md_path = write_tables(rows, args.out)
    png = plot_pareto(rows, args.out)
    ok = sum(r["status"] == "ok" for r in results.values())
    print(f"{ok}/{len(trials)} trials finished; wrote {csv_path}, {md_path}, {png}")
    for name, r in results.items():
        if r["status"] != "ok":
            print(f"  failed: {name} ({r.get('attempts', 0)} attempts), see "
                  f"{trial_log(args.out / 'trials' / name)}")  # fmt: skip
    return 0 if ok == len(trials) else 1
