"""``ecoshift train``: hybrid MPO + Retrace in the batched simulator, checkpoints, curves, export.

    ecoshift train --preset cpu --reward A --seed 1 --out runs/rl_a --export policies/rl_a.onnx

What one run does
-----------------
1. **Warm start** (:mod:`training.warmstart`): the paper's baseline drives ``num_envs`` trucks
   through one training cycle with lead randomisation; the observations set the actor's and
   critic's normalisation, the transitions seed the replay as off-policy data (Dirac behaviour:
   1-step targets), and the actor is behaviour-cloned to the baseline. Cycle 0 of the log is
   this warm-started policy.
2. **Training cycles**: ``num_envs`` trucks drive the training cycle (``ftp_hudds``, lead speed
   re-randomised every 60 s by the env), acting with ``Learner.act(deterministic=False)``, whose
   log-probabilities are the behaviour log mu stored for Retrace. After every
   ``env_steps_per_update`` env steps the learner does one update on ``sequences_per_batch``
   windows. The first ``critic_warmup_updates`` updates train the critic only (actor and dual
   learning rates held at 0): the E-step would otherwise re-weight the cloned policy with an
   untrained critic. A training cycle is exactly one cycle's worth of env steps; at its end every
   truck's episode is cut (flagged truncated, so Retrace bootstraps) and all trucks restart with
   a reset seeded by (seed, cycle), which is what makes resume exact.
3. **Evaluation** after each cycle: one deterministic run (mean torque, most probable gear) on
   the evaluation cycle without randomisation, through ``plant_sim.rollout.run_policy`` (the
   code ``ecoshift evaluate`` uses). **Score** = MPG gain over the baseline in % when
   accel RMSE <= ``eval_rmse_max`` (0.40 m/s²) and 0 collisions, else -inf. The best-scoring
   cycle is kept in ``best.pt``.
4. **Files** in ``--out``: ``last.pt`` (learner + replay + run record, for ``--resume``),
   ``best.pt`` (learner + run record), ``curves.csv`` and ``curves.png``, ``train.log`` (the
   lines the progress bar summarises). With ``--export`` the best policy is written with
   :func:`training.export.export_policy` at the end.

Threads: simulator and learner alternate in one process, so the learner gets both cores by
default (``--threads 2``). Two runs side by side must use ``--threads 1`` each: two 2-thread
torch processes on 2 cores stall in OpenMP (see ``training.config.CPU_PRESET_RATIONALE``).

See ``docs/training.md`` for the presets, the timings and the shipped policies' commands.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from training.config import add_kl_bound_flags, apply_kl_bound_flags

__all__ = ["LOOP_PRESETS", "TrainLoopConfig", "build_parser", "main", "score"]


@dataclass(frozen=True)
class TrainLoopConfig:
    """Settings of the training loop around the learner (not in Table 1)."""

    num_envs: int = 8
    """Trucks simulated together (replay streams). 8 x 29,350 steps of ftp_hudds = 235k
    transitions per training cycle, about one replay capacity of the cpu preset."""
    env_steps_per_update: int = 16
    """Env steps (of all trucks) between learner updates: 1,834 updates per ftp_hudds cycle;
    each update samples 32 x 15 = 480 transitions, so each transition is replayed ~3.7 times."""
    critic_warmup_updates: int = 1000
    """First updates with the actor and the duals frozen (learning rate 0): policy evaluation
    of the cloned policy before any improvement step."""
    bc_steps: int = 3000
    """Behaviour-cloning steps (batch 1024, Adam 1e-3) of the warm start; 0 disables it."""
    bc_std: float = 0.02
    """Torque std (normalised units) the cloned actor starts with: 0.02 x 73 kN·m ~ 1.5 kN·m at
    the wheel, ~0.16 m/s² of exploration noise on this truck."""
    baseline_seed_steps: int = -1
    """Env steps of baseline driving put into the replay at the start; -1 = one whole training
    cycle, 0 = none (and no behaviour cloning data either: the run starts from scratch)."""
    eval_rmse_max: float = 0.40
    """Acceleration RMSE bound (m/s²) for a policy to count as best (issue 5 target)."""
    eval_every_updates: int = 0
    """Also score the actor every this many learner updates inside a training cycle (rows in
    curves.csv with a fractional cycle; a better score replaces best.pt), 0 = only at cycle
    ends. MPO runs here peak
    and then collapse within one cycle (docs/training.md): evaluating only at cycle ends picks
    from 2-3 points of a curve whose peak lies between them. Probes use no random state the
    training uses, so a run with probes trains exactly as one without."""
    gear_explore: float = 0.0
    """Gear exploration epsilon of the behaviour policy: the acting gear command is drawn from
    (1 - epsilon) pi + epsilon uniform(allowed) (log mu is the mixture's, so Retrace corrects
    for it). 0 = the paper (sample pi). Evaluation and the exported file never explore."""
    gear_decision_steps: int = 1
    """Gear decision period in control steps: shifts are masked except on every k-th step, in
    training, in evaluation and (through the policy file's metadata) on the controller. At
    10 Hz, shifting now or 0.1 s later is worth almost the same, so a per-step categorical
    spreads a shift over many steps with p(shift) < 0.5 each and its argmax never shifts
    (docs/training.md); one decision per second makes each decision count. 1 = the paper."""

    bc_shift_weight: float = 1.0
    """Weight of the down/up classes in the clone's gear cross-entropy, which is taken over
    states with a choice only (``training.warmstart.behaviour_clone``)."""
    baseline_share: float = 0.25
    """Share of every batch's windows drawn from the warm-start baseline data, which is kept in
    its own buffer for the whole run. 0 = the baseline rows go into the main replay and leave it
    when it wraps (after ~2,300 updates with the cpu preset: every earlier run collapsed between
    2,250 and 2,750 updates, as the last well-shifted data left)."""
    collision_penalty: float = 10.0
    """Extra negative reward on a step that ends in a collision (terminal). Every eq. (7)
    reward is negative and V ~ -5, so without it terminating would look ~4.5 better than
    driving on."""
    augment: int = 0
    """Synthetic variants of the training cycle appended to it (``plant_sim.cycle_variants``:
    micro-trip shuffle, speed and time scaling), seeded by the run's seed."""

    def __post_init__(self) -> None:
        for name in ("num_envs", "env_steps_per_update", "gear_decision_steps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"TrainLoopConfig.{name}={v!r} must be an int >= 1")
        for name in ("critic_warmup_updates", "bc_steps", "eval_every_updates", "augment"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ValueError(f"TrainLoopConfig.{name}={v!r} must be an int >= 0")
        if not 0.0 <= self.gear_explore < 1.0:
            raise ValueError(
                f"TrainLoopConfig.gear_explore={self.gear_explore!r} must be in [0, 1)"
            )
        if not (isinstance(self.baseline_seed_steps, int) and self.baseline_seed_steps >= -1):
            raise ValueError(
                f"TrainLoopConfig.baseline_seed_steps={self.baseline_seed_steps!r} must be >= -1"
            )
        if not (0.0 < self.bc_std < 1.0):
            raise ValueError(f"TrainLoopConfig.bc_std={self.bc_std!r} must be in (0, 1)")
        if not 0.0 <= self.baseline_share < 1.0:
            raise ValueError(
                f"TrainLoopConfig.baseline_share={self.baseline_share!r} must be in [0, 1)"
            )
        for name in ("bc_shift_weight", "collision_penalty"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"TrainLoopConfig.{name}={v!r} must be finite and >= 0")
        if not (self.eval_rmse_max > 0):
            raise ValueError(f"TrainLoopConfig.eval_rmse_max={self.eval_rmse_max!r} must be > 0")


LOOP_PRESETS: dict[str, TrainLoopConfig] = {
    # 1 s gear decisions, a clone of 6,000 steps, a probe every 500 updates, and 24 env steps
    # of 8 trucks per update (192 new transitions per update, each replayed ~2.5 times)
    "cpu": TrainLoopConfig(
        env_steps_per_update=24, bc_steps=6000, eval_every_updates=500, gear_decision_steps=10
    ),
    "paper": TrainLoopConfig(env_steps_per_update=8),
    "smoke": TrainLoopConfig(
        num_envs=2, env_steps_per_update=16, critic_warmup_updates=30, bc_steps=200
    ),
}
"""Loop settings per learner preset (flags override them)."""

RUN_DEFAULTS: dict[str, dict[str, Any]] = {"smoke": {"cycle": "nycc", "cycles": 1}}
"""``--cycle``/``--cycles`` defaults per preset (else ftp_hudds and 10). ``smoke`` trains a tiny
policy end to end (warm start, one NYCC cycle, evaluation, export) in about a minute: a check
that the whole chain works on this machine, not a policy worth using."""

RUN_FILES = ("last.pt", "best.pt", "curves.csv", "curves.png", "train.log")
"""What a run writes into ``--out`` (and what ``--overwrite`` replaces)."""


def score(mpg_gain_pct: float, accel_rmse: float, collisions: int, rmse_max: float) -> float:
    """Evaluation criterion: the MPG gain (%) if the run is admissible, else -inf."""
    if collisions > 0 or not (accel_rmse <= rmse_max) or not math.isfinite(mpg_gain_pct):
        return -math.inf
    return float(mpg_gain_pct)


def build_parser() -> argparse.ArgumentParser:
    """The ``train`` argument parser."""
    p = argparse.ArgumentParser(
        prog="ecoshift train",
        description="Train the hybrid MPO + Retrace agent in the batched simulator.",
    )
    p.add_argument(
        "--preset", default=None, help="learner preset: cpu, paper or smoke (default cpu)"
    )
    p.add_argument(
        "--smoke",
        action="store_true",
        help="same as --preset smoke: a tiny policy end to end in about a minute",
    )
    p.add_argument("--reward", default="A", choices=("A", "B"), help="eq. (7) weight set")
    p.add_argument("--seed", type=int, default=0, help="seed of everything (default 0)")
    p.add_argument("--out", type=Path, required=True, help="run directory, e.g. runs/rl_a")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run in a non-empty OUT (its checkpoints, curves and log); without it "
        "(or --resume) a non-empty OUT is refused",
    )
    p.add_argument(
        "--cycles",
        type=int,
        default=None,
        help="training cycles to reach in total (default 10; smoke: 1)",
    )
    p.add_argument("--export", type=Path, metavar="P.onnx", help="export the best policy here")
    p.add_argument(
        "--cycle",
        default=None,
        metavar="NAME_OR_CSV",
        help="training cycle (default ftp_hudds; smoke: nycc)",
    )
    p.add_argument(
        "--eval-cycle",
        default=None,
        metavar="NAME_OR_CSV",
        help="evaluation cycle (default: the training cycle)",
    )
    p.add_argument(
        "--threads", type=int, default=1, help="torch threads (default 1, see the module docstring)"
    )
    p.add_argument("--num-envs", type=int, help="trucks simulated together")
    p.add_argument("--env-steps-per-update", type=int, help="env steps between learner updates")
    p.add_argument("--critic-warmup-updates", type=int, help="critic-only updates at the start")
    p.add_argument("--bc-steps", type=int, help="behaviour-cloning steps of the warm start")
    p.add_argument("--baseline-seed-steps", type=int, help="baseline env steps into the replay")
    add_kl_bound_flags(p)
    p.add_argument(
        "--gear-decision-steps",
        type=int,
        help="gear decision period in control steps (shifts masked in between; default 1)",
    )
    p.add_argument(
        "--eval-every-updates",
        type=int,
        metavar="N",
        help="also evaluate every N learner updates within a cycle (rows in curves.csv; "
        "default 0: only at cycle ends)",
    )
    p.add_argument(
        "--gear-explore",
        type=float,
        metavar="EPSILON",
        help="behaviour samples the gear from (1-EPSILON) pi + EPSILON uniform (default 0)",
    )
    p.add_argument("--bc-shift-weight", type=float, help="clone's shift-class weight (default 1)")
    p.add_argument(
        "--baseline-share",
        type=float,
        metavar="F",
        help="share of each batch from the kept warm-start baseline data (default 0.25)",
    )
    p.add_argument(
        "--collision-penalty", type=float, help="extra reward penalty on a collision (default 10)"
    )
    p.add_argument(
        "--augment",
        type=int,
        metavar="N",
        help="append N synthetic variants of the training cycle (default 0)",
    )
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return p


def _loop_config(args: argparse.Namespace) -> TrainLoopConfig:
    base = LOOP_PRESETS.get(args.preset, TrainLoopConfig())
    overrides = {
        k: getattr(args, k)
        for k in (
            "num_envs",
            "env_steps_per_update",
            "critic_warmup_updates",
            "bc_steps",
            "baseline_seed_steps",
            "gear_decision_steps",
            "gear_explore",
            "eval_every_updates",
            "bc_shift_weight",
            "baseline_share",
            "collision_penalty",
            "augment",
        )
        if getattr(args, k) is not None
    }
    return dataclasses.replace(base, **overrides)


def _apply_run_defaults(args: argparse.Namespace) -> None:
    """Fill ``--preset``, ``--cycle`` and ``--cycles`` from ``--smoke`` and the preset."""
    if args.smoke:
        if args.preset not in (None, "smoke"):
            raise ValueError(f"--smoke and --preset {args.preset} contradict each other")
        args.preset = "smoke"
    args.preset = args.preset or "cpu"
    defaults = {"cycle": "ftp_hudds", "cycles": 10, **RUN_DEFAULTS.get(args.preset, {})}
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)


def check_out_dir(out: Path, resume: bool, overwrite: bool, can_resume: bool = True) -> None:
    """Refuse to start a fresh run in a non-empty run directory: starting over deletes its
    checkpoints, and an interrupted new run would leave nothing of either."""
    if resume and overwrite:
        raise ValueError("--resume continues the run in --out, --overwrite replaces it: pick one")
    if resume or overwrite or not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a run directory")
    found = sorted(p.name for p in out.iterdir())
    if found:
        shown = ", ".join(found[:5]) + (", …" if len(found) > 5 else "")
        resume_hint = "--resume continues that run, " if can_resume else ""
        raise ValueError(
            f"--out {out} is not empty ({shown}): {resume_hint}--overwrite replaces it, or "
            "choose another --out"
        )


MIN_DRIVE_M = 10.0
"""A training or evaluation cycle must cover at least this distance: MPG (and so every gain
the run reports and selects by) is undefined on a cycle that stands still."""


def check_drive(cycle) -> None:
    """Refuse a cycle too short to drive on, naming it (a 20 s slice of idle gave MPG 0 and a
    division by zero after minutes of training)."""
    import numpy as np

    v, t = cycle.speed_mps, cycle.time_s
    metres = float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)))
    if metres < MIN_DRIVE_M:
        raise ValueError(
            f"cycle {cycle.name} covers {metres:.0f} m in {cycle.duration_s:.0f} s: training "
            f"and evaluation need a drive of at least {MIN_DRIVE_M:.0f} m"
        )


def best_summary(run: dict[str, Any], rmse_max: float) -> str:
    """The end-of-run line on the kept policy. Cycle 0 (the warm start) is kept as the fallback
    even when no cycle is admissible; the line then says why instead of ``score -inf``."""
    ev = run.get("best_eval") or {}
    what = (
        f"MPG {ev['mpg']:.3f} ({ev['mpg_gain_pct']:+.2f} %), RMSE {ev['accel_rmse']:.3f}, "
        f"{ev['collisions']} collisions"
        if ev
        else "not evaluated"
    )
    head = f"best cycle {run['best_cycle']:g}: {what}"
    if math.isfinite(float(run["best_score"])):
        return f"{head}; score {float(run['best_score']):+.2f} % MPG"
    return (
        f"{head}; no cycle met the bounds (RMSE <= {rmse_max:g} m/s², 0 collisions), so the "
        "warm-started policy of cycle 0 is kept"
    )


def _dbc_sha256() -> str:
    from controller.layout import default_dbc_path

    return hashlib.sha256(Path(default_dbc_path()).read_bytes()).hexdigest()


def _set_lr(optimizer: Any, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


class _Log:
    """train.log writer that also echoes through tqdm (so lines do not break the bar)."""

    def __init__(self, path: Path, echo: bool) -> None:
        self.path = path
        self.echo = echo

    def __call__(self, msg: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(f"{stamp} {msg}\n")
        if self.echo:
            from tqdm import tqdm

            tqdm.write(msg)


def _evaluate(
    actor: Any, cycle: Any, params: Any, torque_scale_nm: float, gear_decision_steps: int
) -> Any:
    from plant_sim.rollout import run_policy
    from training.actor_policy import ActorPolicy

    return run_policy(
        ActorPolicy(actor, torque_scale_nm),
        cycle,
        params,
        record_trace=False,
        gear_decision_steps=gear_decision_steps,
    )


def _eval_reward(
    actor: Any,
    cycle: Any,
    params: Any,
    reward: str,
    torque_scale: float,
    gear_decision_steps: int,
) -> float:
    """Mean per-step reward of the deterministic actor on the evaluation cycle (no noise)."""
    import torch

    from plant_sim.env import VecPlantEnv

    env = VecPlantEnv(
        1,
        cycle,
        params,
        reward=reward,
        terminate_on_collision=False,
        autoreset=False,
        gear_decision_steps=gear_decision_steps,
    )
    obs, info = env.reset(seed=0)
    total, steps = 0.0, 0
    gears = np.array([-1, 0, 1])
    with torch.no_grad():
        for _ in range(env.model.num_steps):
            out = actor(
                torch.as_tensor(obs, dtype=torch.float32),
                torch.as_tensor(info["gear_mask"], dtype=torch.float32),
            )
            t = np.clip(out.mean.numpy(), -1, 1) * torque_scale
            g = gears[out.gear_logits.argmax(-1).numpy()]
            obs, r, _term, trunc, info = env.step((t, g))
            total += float(r[0])
            steps += 1
            if trunc[0]:
                break
    return total / max(steps, 1)


def selection_rule(run: dict[str, Any], loop: TrainLoopConfig, eval_cycle: str) -> str:
    """The checkpoint selection, in words, for the log and the policy file's metadata.

    The rule: the highest :func:`score` among the evaluations on ``eval_cycle`` (by default
    the training cycle itself, never a held-out one), every ``eval_every_updates`` updates and
    at each cycle end; the final policy's figures are given beside the pick so a peak can be
    told from the end of the run.
    """
    best, final = run.get("best_eval", {}), run.get("final_eval", {})
    every = f"every {loop.eval_every_updates} updates and " if loop.eval_every_updates else ""
    text = (
        f"best score on {eval_cycle} ({every}at cycle ends; score = MPG gain % if accel RMSE "
        f"<= {loop.eval_rmse_max} and no collision): picked update {run.get('best_updates', 0)}"
        f" (gain {best.get('mpg_gain_pct', math.nan):+.2f} %, RMSE "
        f"{best.get('accel_rmse', math.nan):.3f}, {best.get('shifts', 0)} shifts)"
    )
    if final:
        text += (
            f"; final update {final['updates']}: gain {final['mpg_gain_pct']:+.2f} %, RMSE "
            f"{final['accel_rmse']:.3f}, {final['shifts']} shifts"
        )
    return text


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift train``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        _apply_run_defaults(args)
        check_out_dir(args.out, args.resume, args.overwrite)
        from plant_sim.cycles import load_cycle

        for c in (args.cycle, args.eval_cycle or args.cycle):  # before torch and --out
            check_drive(load_cycle(c))
        return _train(args, argv)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"ecoshift train: error: {exc}", file=sys.stderr)
        return 2


def _train(args: argparse.Namespace, argv: list[str]) -> int:
    import torch
    from tqdm import tqdm

    from plant_sim.cycle_variants import augmented_mix
    from plant_sim.cycles import load_cycle
    from plant_sim.env import VecPlantEnv
    from plant_sim.params import PlantParams
    from plant_sim.reward import WEIGHT_SETS
    from plant_sim.rollout import make_policy, run_policy
    from training.checkpoint import load_checkpoint, restore_replay, save_checkpoint
    from training.config import get_preset
    from training.curves import append_row, plot_curves, truncate_rows
    from training.export import PolicyMetadata, Provenance, _git_commit, export_policy
    from training.learner import Learner
    from training.networks import obs_stats_from_samples
    from training.replay import SequenceReplay, Transitions, concat_batches
    from training.warmstart import behaviour_clone, collect_baseline, next_state

    t_start = time.perf_counter()
    preset = get_preset(args.preset)
    loop = _loop_config(args)
    if args.cycles < 0:
        raise ValueError(f"--cycles={args.cycles} must be >= 0")
    if args.threads < 1:
        raise ValueError(f"--threads={args.threads} must be >= 1")
    if args.export is not None and args.export.suffix != ".onnx":
        raise ValueError(f"--export {args.export} must end in .onnx")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    last_path, best_path = out / "last.pt", out / "best.pt"
    csv_path, png_path = out / "curves.csv", out / "curves.png"
    if args.overwrite:  # asked for: replace the run's own files (nothing else in --out)
        for name in RUN_FILES:
            (out / name).unlink(missing_ok=True)
    log = _Log(out / "train.log", echo=not args.no_progress)
    log(
        f"train {out}: preset {args.preset}, reward {args.reward}, seed {args.seed}, cycle "
        f"{args.cycle}, {args.cycles} cycles"
        + ("" if args.resume else "; evaluating the baseline, then the warm start")
    )
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    params = PlantParams()
    train_cycle = augmented_mix(load_cycle(args.cycle), loop.augment, args.seed)
    eval_cycle = load_cycle(args.eval_cycle or args.cycle)
    env = VecPlantEnv(
        loop.num_envs,
        train_cycle,
        params,
        reward=args.reward,
        randomize_lead=True,
        terminate_on_collision=True,
        seed=args.seed,
        gear_decision_steps=loop.gear_decision_steps,
    )
    steps_per_cycle = env.model.num_steps
    torque_scale = float(env.wheel_torque_max_nm)
    lcfg = preset.learner
    lcfg = apply_kl_bound_flags(lcfg, args)
    replay = SequenceReplay(
        loop.num_envs, preset.replay.capacity_transitions, lcfg.retrace_steps, seed=args.seed
    )
    seed_steps = steps_per_cycle if loop.baseline_seed_steps < 0 else loop.baseline_seed_steps
    # The warm-start baseline data in its own buffer, sampled at a fixed share of every batch
    # for the whole run (None: it goes into the main replay and leaves it when that wraps).
    base_replay = (
        SequenceReplay(
            loop.num_envs,
            max(1, seed_steps) * loop.num_envs,
            lcfg.retrace_steps,
            seed=args.seed + 104_729,
        )
        if loop.baseline_share > 0 and seed_steps > 0
        else None
    )
    n_base_windows = (
        0 if base_replay is None else round(loop.baseline_share * lcfg.sequences_per_batch)
    )

    def sample_batch() -> Any:
        if n_base_windows == 0:
            return replay.sample(lcfg.sequences_per_batch)
        return concat_batches(
            replay.sample(lcfg.sequences_per_batch - n_base_windows),
            base_replay.sample(n_base_windows),
        )

    command = shlex.join(["ecoshift", "train", *argv])

    if args.resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"--resume: {last_path} does not exist")
        payload = load_checkpoint(last_path)
        run = dict(payload["run"])
        # runs recorded before a loop setting existed ran with its default
        run["loop"] = {**dataclasses.asdict(TrainLoopConfig()), **run.get("loop", {})}
        for key, want in (
            ("preset", args.preset),
            ("reward_set", args.reward),
            ("seed", args.seed),
            ("loop", dataclasses.asdict(loop)),
            ("learner_config", lcfg.to_dict()),
            ("training_cycle_names", [train_cycle.name]),
        ):
            if run.get(key) != want:
                raise ValueError(
                    f"--resume: {last_path} was trained with {key}={run.get(key)!r}, "
                    f"this command has {want!r}"
                )
        learner = Learner.from_state_dict(payload["learner"], num_threads=args.threads)
        if not restore_replay(payload, replay):
            raise ValueError(f"--resume: {last_path} holds no replay")
        if base_replay is not None and not restore_replay(payload, base_replay, "baseline_replay"):
            raise ValueError(f"--resume: {last_path} holds no baseline replay")
        kept = truncate_rows(csv_path, int(run["training_cycles"]))
        log(
            f"resumed {last_path}: cycle {run['training_cycles']}, "
            f"{learner.num_updates} updates, {len(replay)} transitions, {kept} log rows"
        )
    else:
        baseline_eval = run_policy(
            make_policy("baseline", params), eval_cycle, params, record_trace=False
        ).metrics
        log(
            f"baseline on {eval_cycle.name}: MPG {baseline_eval.mpg:.3f}; warm start: "
            f"{loop.num_envs} trucks x {seed_steps} steps of baseline driving"
            + (f", then {loop.bc_steps} behaviour-cloning steps" if loop.bc_steps else "")
        )
        if seed_steps > 0:
            data = collect_baseline(
                env,
                seed_steps,
                torque_scale,
                replay=replay if base_replay is None else base_replay,
                seed=args.seed + 7919,
                collision_penalty=loop.collision_penalty,
            )
            obs_mean, obs_std = obs_stats_from_samples(data.obs)
        else:
            data = None
            # No baseline data: centre and scale from nominal ranges (speed 0-30 m/s,
            # accelerations +-2 m/s^2, gears 1-10).
            obs_mean = np.array([15.0, 0.0, 0.0, 5.5])
            obs_std = np.array([8.0, 1.0, 1.0, 3.0])
        learner = Learner(lcfg, obs_mean, obs_std, seed=args.seed, num_threads=args.threads)
        bc = {}
        if data is not None:
            # the critic starts at the baseline's discounted return, not at 0 (docs/training.md)
            learner.set_value_offset(data.reward_mean / (1.0 - lcfg.discount))
        if data is not None and loop.bc_steps > 0:
            bc = behaviour_clone(
                learner.actor,
                data,
                loop.bc_steps,
                std_target=loop.bc_std,
                seed=args.seed,
                shift_weight=loop.bc_shift_weight,
            )
            learner.target_actor.load_state_dict(learner.actor.state_dict())
        log(
            f"warm start: {(base_replay or replay).transitions_added} baseline transitions"
            f"{'' if base_replay is None else f' (kept, {n_base_windows} windows per batch)'}, "
            f"baseline reward/step {data.reward_mean if data else float('nan'):.4f}, "
            + ", ".join(f"{k} {v:.4g}" for k, v in bc.items())
        )
        run = {
            "torque_scale_nm": torque_scale,
            "control_period_s": float(params.control_period_s),
            "gear_decision_steps": loop.gear_decision_steps,
            "dbc_sha256": _dbc_sha256(),
            "gear_ratios": [float(r) for r in params.vehicle.drivetrain.gear_ratios],
            "final_drive": float(params.vehicle.drivetrain.final_drive_ratio),
            "reward_weights": [float(w) for w in WEIGHT_SETS[args.reward]],
            "reward_set": args.reward,
            "command": command,
            "seed": int(args.seed),
            "git_commit": _git_commit(),
            "wall_time_s": 0.0,
            "preset": args.preset,
            "training_cycles": 0,
            "training_cycle_names": [train_cycle.name],
            "eval_cycle_name": eval_cycle.name,
            "loop": dataclasses.asdict(loop),
            "learner_config": lcfg.to_dict(),
            "env_steps": 0,
            "baseline_eval_mpg": float(baseline_eval.mpg),
            "baseline_eval_accel_rmse": float(baseline_eval.accel_rmse),
            "baseline_eval_shifts": int(baseline_eval.shifts),
            "best_cycle": -1,
            "best_score": -math.inf,
            "best_eval": {},
            "bc": {k: float(v) for k, v in bc.items()},
        }

    base_mpg = float(run["baseline_eval_mpg"])
    wall_offset = float(run["wall_time_s"])
    last_metrics: dict[str, float] = {}

    def elapsed() -> float:
        return wall_offset + (time.perf_counter() - t_start)

    def evaluate_and_record(
        cycle_idx: float, train_stats: dict[str, float], probe: bool = False
    ) -> None:
        """Score the current actor, write the CSV row and the checkpoints for ``cycle_idx``.

        A probe (``probe=True``, inside a cycle: ``cycle_idx`` = cycles done + the fraction of
        this one) writes its row and, if it is the best so far, best.pt; it leaves the cycle
        count and last.pt (the resume point) alone.
        """
        res = _evaluate(learner.actor, eval_cycle, params, torque_scale, loop.gear_decision_steps)
        m = res.metrics
        gain = 100.0 * (m.mpg / base_mpg - 1.0)
        s = score(gain, m.accel_rmse, m.collisions, loop.eval_rmse_max)
        eval_r = _eval_reward(
            learner.actor, eval_cycle, params, args.reward, torque_scale, loop.gear_decision_steps
        )
        is_best = s > float(run["best_score"]) or (cycle_idx == 0 and run["best_cycle"] < 0)
        if not probe:
            run["training_cycles"] = int(cycle_idx)
            run["env_steps"] = int(env_steps)
            run["final_eval"] = {
                "updates": learner.num_updates,
                "mpg_gain_pct": float(gain),
                "accel_rmse": float(m.accel_rmse),
                "shifts": int(m.shifts),
                "score": s,
            }
        run["wall_time_s"] = elapsed()
        if is_best:
            run["best_cycle"] = cycle_idx
            run["best_updates"] = learner.num_updates
            run["best_score"] = s
            run["best_eval"] = {
                "mpg": float(m.mpg),
                "mpg_gain_pct": float(gain),
                "accel_rmse": float(m.accel_rmse),
                "shifts": int(m.shifts),
                "collisions": int(m.collisions),
            }
        lm = last_metrics
        row = {
            "cycle": cycle_idx,
            "env_steps": int(env_steps),
            "learner_updates": learner.num_updates,
            "wall_time_s": run["wall_time_s"],
            "train_reward_mean": train_stats.get("reward", math.nan),
            "train_episodes": train_stats.get("episodes", 0),
            "train_mpg": train_stats.get("mpg", math.nan),
            "train_collisions": train_stats.get("collisions", 0),
            "eval_reward_mean": eval_r,
            "eval_mpg": float(m.mpg),
            "eval_mpg_gain_pct": gain,
            "eval_accel_rmse": float(m.accel_rmse),
            "eval_shifts": int(m.shifts),
            "eval_collisions": int(m.collisions),
            "eval_min_gap_m": float(m.min_gap_m),
            "eval_score": s,
            "is_best": int(is_best),
            "critic_loss": lm.get("losses/critic", math.nan),
            "q_mean": lm.get("critic/q_mean", math.nan),
            "eta": lm.get("mpo/eta", math.nan),
            "alpha_mean": lm.get("mpo/alpha_mean", math.nan),
            "alpha_gear": lm.get("mpo/alpha_gear", math.nan),
            "kl_mean_rel": lm.get("mpo/kl_mean_rel", math.nan),
            "kl_gear_rel": lm.get("mpo/kl_gear_rel", math.nan),
            "kl_q_rel": lm.get("mpo/kl_q_rel", math.nan),
            "policy_std_mean": lm.get("policy/std_mean", math.nan),
            "gear_entropy": lm.get("policy/gear_entropy", math.nan),
            "retrace_c_mean": lm.get("retrace/c_mean", math.nan),
        }
        append_row(csv_path, row)
        plot_curves(csv_path, png_path, title=f"{out.name}: reward {args.reward}, seed {args.seed}")
        if is_best:
            save_checkpoint(best_path, learner, None, run)
        if not probe:
            save_checkpoint(last_path, learner, replay, run, baseline_replay=base_replay)
        log(
            f"{'probe' if probe else 'cycle'} {cycle_idx:g}: eval MPG {m.mpg:.3f} "
            f"({gain:+.2f} %), RMSE {m.accel_rmse:.3f}, "
            f"shifts {m.shifts}, collisions {m.collisions}, reward/step {eval_r:.4f}; train "
            f"reward/step {row['train_reward_mean']:.4f}, {learner.num_updates} updates"
            + (" [best]" if is_best else "")
        )
        bar.set_postfix(
            reward=f"{eval_r:.4f}",
            mpg=f"{m.mpg:.2f}",
            gain=f"{gain:+.1f}%",
            rmse=f"{m.accel_rmse:.3f}",
            shifts=int(m.shifts),
        )

    env_steps = int(run["env_steps"])
    start_cycle = int(run["training_cycles"])
    total_steps = max(args.cycles - start_cycle, 0) * steps_per_cycle
    bar = tqdm(
        total=total_steps,
        unit="step",
        desc=f"train {out.name}",
        disable=args.no_progress,
        mininterval=2.0,
        smoothing=0.05,
    )
    if not args.resume:
        evaluate_and_record(0, {})
        start_cycle = 0
    log(
        f"preset {args.preset}: {lcfg.batch_layout()}; loop {dataclasses.asdict(loop)}; "
        f"{steps_per_cycle} steps per cycle, threads {args.threads}"
    )

    for cycle_idx in range(start_cycle + 1, args.cycles + 1):
        obs, info = env.reset(seed=args.seed * 100_003 + cycle_idx)
        mask = info["gear_mask"]
        reward_sum, episodes, mpg_sum, collisions = 0.0, 0, 0.0, 0
        for k in range(steps_per_cycle):
            act = learner.act(obs, mask, deterministic=False, gear_explore=loop.gear_explore)
            torque_nm = np.clip(act.torque_norm, -1.0, 1.0).astype(np.float64) * torque_scale
            obs2, reward, term, trunc, info2 = env.step((torque_nm, act.gear_cmd - 1))
            reward = reward - loop.collision_penalty * term  # terminal = collision
            done = term | trunc
            next_obs, next_mask = next_state(obs2, info2["gear_mask"], done, info2)
            replay.add(
                Transitions(
                    obs=obs.astype(np.float32),
                    gear_mask=mask.astype(np.float32),
                    torque_norm=act.torque_norm,
                    gear_cmd=act.gear_cmd,
                    reward=reward.astype(np.float32),
                    terminal=term,
                    truncated=trunc | (k == steps_per_cycle - 1),
                    log_mu_c=act.log_mu_c,
                    log_mu_d=act.log_mu_d,
                    next_obs=next_obs,
                    next_gear_mask=next_mask,
                )
            )
            reward_sum += float(reward.sum())
            if "episode" in info2:
                rows = np.flatnonzero(info2["_episode"])
                episodes += rows.size
                mpg_sum += float(np.nansum(info2["episode"]["mpg"][rows]))
                collisions += int(np.nansum(info2["episode"]["collisions"][rows]))
            obs, mask = obs2, info2["gear_mask"]
            env_steps += 1
            if (
                len(replay) + (0 if base_replay is None else len(base_replay))
                >= preset.replay.min_transitions_to_learn
                and len(replay) >= 1  # the learner's own data has begun
                and env_steps % loop.env_steps_per_update == 0
            ):
                frozen = learner.num_updates < loop.critic_warmup_updates
                _set_lr(learner.actor_optimizer, 0.0 if frozen else lcfg.actor_lr)
                _set_lr(learner.dual_optimizer, 0.0 if frozen else lcfg.dual_lr)
                last_metrics = learner.update(sample_batch())
                if not all(math.isfinite(v) for v in last_metrics.values()):
                    bad = {k: v for k, v in last_metrics.items() if not math.isfinite(v)}
                    raise RuntimeError(f"update {learner.num_updates}: non-finite metrics {bad}")
                every = loop.eval_every_updates
                if (
                    every
                    and learner.num_updates % every == 0
                    and learner.num_updates > loop.critic_warmup_updates  # the actor moves
                    and k < steps_per_cycle - 1
                ):
                    done_frac = round((k + 1) / steps_per_cycle, 4)
                    evaluate_and_record(cycle_idx - 1 + done_frac, {}, probe=True)
            if k % 500 == 499:
                bar.update(500)
        bar.update(steps_per_cycle % 500)
        stats = {
            "reward": reward_sum / (steps_per_cycle * loop.num_envs),
            "episodes": episodes,
            "mpg": mpg_sum / episodes if episodes else math.nan,
            "collisions": collisions,
        }
        evaluate_and_record(cycle_idx, stats)
    bar.close()

    run["selection"] = selection_rule(run, loop, eval_cycle.name)
    save_checkpoint(last_path, learner, replay, run, baseline_replay=base_replay)
    log(
        f"done: {run['training_cycles']} cycles, {learner.num_updates} updates, "
        f"{run['wall_time_s']:.0f} s; {best_summary(run, loop.eval_rmse_max)}; "
        f"selection: {run['selection']}"
    )
    if args.export is not None:
        best = load_checkpoint(best_path)
        brun = best["run"]
        best_learner = Learner.from_state_dict(best["learner"], num_threads=args.threads)
        meta = PolicyMetadata(
            torque_scale_nm=float(brun["torque_scale_nm"]),
            control_period_s=float(brun["control_period_s"]),
            dbc_sha256=str(brun["dbc_sha256"]),
            gear_ratios=tuple(brun["gear_ratios"]),
            final_drive=float(brun["final_drive"]),
            reward_weights=tuple(brun["reward_weights"]),
            reward_set=str(brun["reward_set"]),
            gear_decision_steps=int(brun["gear_decision_steps"]),
            provenance=Provenance(
                command=str(run["command"]),
                seed=int(run["seed"]),
                git_commit=str(run["git_commit"]),
                wall_time_s=float(run["wall_time_s"]),
                preset=str(run["preset"]),
                training_cycles=int(brun["training_cycles"]),
                training_cycle_names=tuple(run["training_cycle_names"]),
                learner_updates=int(best_learner.num_updates),
                export_command=command,
                export_git_commit=_git_commit(),
                selection=str(run["selection"]),
            ),
        )
        rep = export_policy(best_learner.actor, args.export, meta)
        log(
            f"exported cycle {brun['best_cycle']:g}, update {best_learner.num_updates} "
            f"({brun['best_eval']}) to {rep.path} "
            f"sha256 {rep.sha256[:16]}…, manifest {rep.manifest_path}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
