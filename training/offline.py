"""``ecoshift train --from-logs``: hybrid MPO + Retrace from logged CAN traffic only.

    ecoshift train --from-logs runs/logs/*.blf --out runs/offline --export policies/rl_offline.onnx

What one run does (no simulator call anywhere: the data are the logs, the reward is eq. (7)
recomputed from logged signals, ``training.from_logs``):

1. **Logs -> transitions** (:func:`training.from_logs.transitions_from_logs`) and the
   data-quality report: frames, decoded, bad records, unknown IDs, gaps, segments, and the
   transitions kept or dropped with the reason. Each log file is one replay stream; each segment
   one episode, cut as *truncated* (Retrace bootstraps; nothing on the bus says "terminal").
2. **Behaviour probabilities.** Rows whose behaviour frames (EcoBhvTorque / EcoBhvGear) match the
   applied action keep the logged log mu. Rows without (baseline or foreign-controller logs,
   human drivers, or periods where the safety supervisor changed the sampled action) have no
   known mu; ``--missing-mu`` picks mpo_notes Sec. 5's fallback and the run says which:
   ``dirac`` (default; option c): mu is treated as deterministic, pi/mu ~ 0, so those rows get
   1-step expected-SARSA targets r + gamma V(s'), unbiased for the target policy and the same
   treatment the simulator trainer gives its baseline warm-start data;
   ``bc`` (option a): a behaviour-cloned estimate mu-hat (Gaussian torque, categorical gear,
   fitted by maximum likelihood on those rows) goes into the Retrace traces; a narrow mu-hat
   makes pi/mu-hat small, so the trace still shrinks towards 1-step TD.
3. **Warm start**: observation normalisation from the logged states; the actor cloned to the
   logged actions (``training.warmstart.behaviour_clone``), so MPO improves the logging policy
   within its KL bounds instead of starting from a random actor far from the data (the
   offline-RL risk of mpo_notes Sec. 5: the E-step scores actions the log never tried).
4. ``--critic-warmup-updates`` critic-only updates (actor and duals frozen), then ``--updates``
   MPO + Retrace updates of ``training.learner.Learner`` on windows from the replay.
5. ``OUT/last.pt`` (learner + run record), ``OUT/curves.csv`` (losses every 100 updates),
   ``OUT/quality.json``; with ``--export`` the policy file, whose metadata names the logs
   (path, SHA-256), their collect manifests (path, SHA-256, cycles, seeds, logging policy), the
   training seed and command (``ecoshift.offline``).

``ecoshift collect-train`` (:func:`iterate_main`) repeats collect -> train from logs -> export
-> collect with the new policy for N rounds.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from training.config import add_kl_bound_flags, apply_kl_bound_flags

__all__ = ["build_parser", "fit_behaviour_model", "iterate_main", "main", "train_from_logs"]


OFFLINE_RUN_FILES = ("last.pt", "curves.csv", "quality.json", "run.json")
"""What an offline run writes into ``--out`` (and what ``--overwrite`` replaces)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift train --from-logs",
        description="Train the hybrid MPO + Retrace agent from CAN logs only (no simulator).",
    )
    p.add_argument(
        "--from-logs",
        dest="logs",
        nargs="+",
        type=Path,
        required=True,
        metavar="LOG",
        help="CAN logs (.blf/.asc/.log/.trc/.csv[.gz])",
    )
    p.add_argument("--dbc", type=Path, default=None, help="DBC (default: the shipped ecoshift DBC)")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run in a non-empty OUT (its checkpoint, curves, quality and run "
        "record); without it a non-empty OUT is refused",
    )
    p.add_argument("--export", type=Path, metavar="P.onnx", help="export the trained policy here")
    p.add_argument("--preset", default="cpu", help="learner preset: cpu or paper (default cpu)")
    p.add_argument("--reward", default="A", choices=("A", "B"), help="eq. (7) weight set")
    p.add_argument("--seed", type=int, default=0, help="seed of the learner (default 0)")
    p.add_argument("--updates", type=int, default=3000, help="MPO updates after the warm-up")
    p.add_argument(
        "--critic-warmup-updates",
        type=int,
        default=500,
        help="critic-only updates first (default 500)",
    )
    p.add_argument("--bc-steps", type=int, default=2000, help="behaviour-cloning steps (0: none)")
    p.add_argument(
        "--bc-shift-weight",
        type=float,
        default=1.0,
        help="weight of the shift classes in the clone's gear loss, which is taken over "
        "states with a gear choice only (default 1)",
    )
    p.add_argument(
        "--missing-mu",
        choices=("dirac", "bc"),
        default="dirac",
        help="fallback where behaviour probabilities are absent (mpo_notes Sec. 5)",
    )
    p.add_argument(
        "--init",
        type=Path,
        metavar="CKPT",
        help="start from this learner checkpoint (no warm start)",
    )
    p.add_argument("--control-period", type=float, default=0.1, help="control period T (s)")
    p.add_argument(
        "--gear-decision-steps",
        type=int,
        default=1,
        help="gear decision period of the trained policy in control periods (default 1)",
    )
    add_kl_bound_flags(p)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return p


def _manifests_for(logs: list[Path]) -> list[dict]:
    """Collect manifests (``manifest.json`` beside a log) that list the given logs."""
    from training.from_logs import sha256_of

    out: dict[str, dict] = {}
    for log in logs:
        m = log.parent / "manifest.json"
        if not m.is_file() or str(m) in out:
            continue
        try:
            doc = json.loads(m.read_text())
        except (OSError, ValueError):
            continue
        names = {r.get("log") for r in doc.get("runs", [])}
        if not names & {lg.name for lg in logs}:
            continue
        out[str(m)] = {
            "path": str(m),
            "sha256": sha256_of(m),
            "command": doc.get("command", ""),
            "policy": doc.get("policy"),
            "policy_sha256": doc.get("policy_sha256"),
            "cycles": doc.get("cycles", []),
            "seeds": doc.get("seeds", []),
        }
    return list(out.values())


def fit_behaviour_model(obs, mask, torque, gear, steps: int, seed: int = 0):
    """mu-hat: a small Gaussian-torque x categorical-gear actor fitted by maximum likelihood
    (mpo_notes Sec. 5 a). Returns ``f(obs, mask, torque, gear) -> (log_mu_c, log_mu_d)``."""
    import torch

    from training.losses import gaussian_log_prob
    from training.networks import Actor, obs_stats_from_samples

    gen = torch.Generator().manual_seed(seed)
    mean, std = obs_stats_from_samples(obs)
    torch.manual_seed(seed)
    model = Actor(mean, std, hidden_sizes=(64, 64), std_min=1e-3)
    o, m = torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(mask, dtype=torch.float32)
    t, g = torch.as_tensor(torque, dtype=torch.float32), torch.as_tensor(gear)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    n = o.shape[0]
    for _ in range(max(steps, 1)):
        idx = torch.randint(0, n, (min(1024, n),), generator=gen)
        out = model(o[idx], m[idx])
        nll = -gaussian_log_prob(t[idx], out.mean, out.std).mean()
        ce = torch.nn.functional.cross_entropy(out.gear_logits, g[idx])
        opt.zero_grad(set_to_none=True)
        (nll + ce).backward()
        opt.step()

    @torch.no_grad()
    def log_mu(obs2, mask2, torque2, gear2):
        out = model(torch.as_tensor(obs2), torch.as_tensor(mask2))
        lc = gaussian_log_prob(torch.as_tensor(torque2), out.mean, out.std)
        ld = torch.log_softmax(out.gear_logits, -1).gather(-1, torch.as_tensor(gear2)[:, None])
        return lc.numpy().astype(np.float32), ld[:, 0].numpy().astype(np.float32)

    return log_mu


def _with_mu(tr, log_mu_c, log_mu_d, rows):
    from dataclasses import replace

    c = tr.log_mu_c.copy()
    d = tr.log_mu_d.copy()
    c[rows] = log_mu_c[rows]
    d[rows] = log_mu_d[rows]
    return replace(tr, log_mu_c=c, log_mu_d=d)


def _set_lr(optimizer: Any, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def train_from_logs(args: argparse.Namespace, argv: list[str]) -> dict:
    """The whole run (see the module docstring); returns the run record."""
    import torch
    from tqdm import tqdm

    from controller.layout import default_dbc_path
    from plant_sim.reward import RewardConfig
    from training.checkpoint import load_checkpoint, save_checkpoint
    from training.config import get_preset
    from training.export import _git_commit
    from training.from_logs import (
        MU_SOURCES,
        AlignConfig,
        RewardModel,
        sha256_of,
        transitions_from_logs,
    )
    from training.learner import Learner
    from training.networks import obs_stats_from_samples
    from training.replay import SequenceReplay
    from training.warmstart import BaselineData, behaviour_clone

    t0 = time.perf_counter()
    for name in ("updates", "critic_warmup_updates", "bc_steps"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 0")
    if args.export is not None and args.export.suffix != ".onnx":
        raise ValueError(f"--export {args.export} must end in .onnx")
    for log in args.logs:
        if not log.is_file():
            raise FileNotFoundError(f"log {log} does not exist")
    preset = get_preset(args.preset)
    lcfg = apply_kl_bound_flags(preset.learner, args)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if getattr(args, "overwrite", False):  # asked for: only the run's own files go
        for name in OFFLINE_RUN_FILES:
            (out / name).unlink(missing_ok=True)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    command = shlex.join(["ecoshift", "train", *argv])
    dbc = Path(args.dbc) if args.dbc else Path(default_dbc_path())
    model = RewardModel(reward=RewardConfig.named(args.reward))

    data = transitions_from_logs(
        args.logs,
        dbc,
        model,
        AlignConfig(
            control_period_s=args.control_period, gear_decision_steps=args.gear_decision_steps
        ),
    )
    rep = data.report
    if data.num_transitions == 0:
        print(rep.render())
        raise ValueError("the logs hold no usable transition (see the report above)")
    segs = data.segments
    missing_rows = sum(int((s.mu_source != 0).sum()) for s in segs)
    mu_note = "behaviour log-probabilities from the logs' EcoBhvTorque/EcoBhvGear frames"
    if missing_rows:
        share = 100.0 * missing_rows / data.num_transitions
        if args.missing_mu == "bc":
            all_obs = data.concat("obs")
            src = np.concatenate([s.mu_source for s in segs])
            rows = src != 0
            log_mu = fit_behaviour_model(
                all_obs[rows],
                data.concat("gear_mask")[rows],
                data.concat("torque_norm")[rows],
                data.concat("gear_cmd")[rows],
                steps=max(args.bc_steps, 500),
                seed=args.seed,
            )
            new = []
            for s in segs:
                t = s.transitions
                lc, ld = log_mu(t.obs, t.gear_mask, t.torque_norm, t.gear_cmd)
                r = s.mu_source != 0
                from dataclasses import replace

                new.append(
                    replace(
                        s,
                        transitions=_with_mu(t, lc, ld, r),
                        mu_source=np.where(r, MU_SOURCES.index("bc"), s.mu_source),
                    )
                )
            segs = new
            rep.mu.clear()
            for s in segs:
                for i, c in zip(*np.unique(s.mu_source, return_counts=True)):
                    rep.mu[MU_SOURCES[int(i)]] += int(c)
            mu_note = (
                f"behaviour probabilities absent in {missing_rows} of {data.num_transitions} "
                f"rows ({share:.1f} %): estimated by behaviour cloning (mu-hat, mpo_notes "
                "Sec. 5 a) and used in the Retrace traces"
            )
        else:
            mu_note = (
                f"behaviour probabilities absent in {missing_rows} of {data.num_transitions} "
                f"rows ({share:.1f} %): treated as deterministic behaviour (Dirac), so those "
                "rows get 1-step expected-SARSA targets (mpo_notes Sec. 5 c)"
            )
    rep.notes.append(mu_note)
    print(rep.render(), flush=True)
    (out / "quality.json").write_text(json.dumps(rep.as_dict(), indent=2) + "\n")

    # Replay: one stream per log file, each segment an episode.
    sources = sorted({s.source for s in segs})
    per = {src: sum(len(s) for s in segs if s.source == src) for src in sources}
    cap = max(max(per.values()), lcfg.retrace_steps)
    replay = SequenceReplay(len(sources), cap * len(sources), lcfg.retrace_steps, seed=args.seed)
    for s in segs:
        replay.add_trajectory(sources.index(s.source), s.transitions)

    all_obs = np.concatenate([s.transitions.obs for s in segs])
    if args.init is not None:
        payload = load_checkpoint(args.init)
        learner = Learner.from_state_dict(payload["learner"], num_threads=args.threads)
        bc: dict[str, float] = {}
    else:
        obs_mean, obs_std = obs_stats_from_samples(all_obs)
        learner = Learner(lcfg, obs_mean, obs_std, seed=args.seed, num_threads=args.threads)
        # the critic starts at the logged policy's discounted return (docs/training.md)
        all_r = np.concatenate([s.transitions.reward for s in segs])
        learner.set_value_offset(float(all_r.mean()) / (1.0 - lcfg.discount))
        bc = {}
        if args.bc_steps > 0:
            stds = np.concatenate([s.torque_std for s in segs])
            stds = stds[np.isfinite(stds)]
            std_target = float(np.clip(np.median(stds), 0.011, 0.5)) if stds.size else 0.02
            bdata = BaselineData(
                obs=all_obs,
                gear_mask=np.concatenate([s.transitions.gear_mask for s in segs]),
                torque_norm=np.clip(
                    np.concatenate([s.transitions.torque_norm for s in segs]), -1, 1
                ),
                gear_cmd=np.concatenate([s.transitions.gear_cmd for s in segs]),
                reward_mean=float(np.concatenate([s.transitions.reward for s in segs]).mean()),
                transitions=0,
            )
            bc = behaviour_clone(
                learner.actor,
                bdata,
                args.bc_steps,
                std_target=std_target,
                shift_weight=args.bc_shift_weight,
                seed=args.seed,
            )
            learner.target_actor.load_state_dict(learner.actor.state_dict())
        print("warm start: " + ", ".join(f"{k} {v:.4g}" for k, v in bc.items()), flush=True)

    total = args.critic_warmup_updates + args.updates
    csv_path = out / "curves.csv"
    csv_path.unlink(missing_ok=True)
    bar = tqdm(
        total=total,
        unit="upd",
        desc=f"offline {out.name}",
        disable=args.no_progress,
        mininterval=2.0,
    )
    metrics: dict[str, float] = {}
    writer = None
    with open(csv_path, "w", newline="") as fh:
        for i in range(total):
            frozen = i < args.critic_warmup_updates
            _set_lr(learner.actor_optimizer, 0.0 if frozen else lcfg.actor_lr)
            _set_lr(learner.dual_optimizer, 0.0 if frozen else lcfg.dual_lr)
            metrics = learner.update(replay.sample(lcfg.sequences_per_batch))
            if not all(math.isfinite(v) for v in metrics.values()):
                bad = {k: v for k, v in metrics.items() if not math.isfinite(v)}
                raise RuntimeError(f"update {learner.num_updates}: non-finite metrics {bad}")
            if i % 100 == 0 or i == total - 1:
                row = {"update": learner.num_updates, "critic_warmup": int(frozen), **metrics}
                if writer is None:
                    writer = csv.DictWriter(fh, fieldnames=list(row))
                    writer.writeheader()
                writer.writerow(row)
                fh.flush()
                bar.set_postfix(
                    critic=f"{metrics['losses/critic']:.4f}",
                    q=f"{metrics['critic/q_mean']:.2f}",
                    kl_mean=f"{metrics['mpo/kl_mean_rel']:.2f}",
                    c=f"{metrics['retrace/c_mean']:.3f}",
                )
            bar.update(1)
    bar.close()

    logs = [{"path": str(p), "sha256": sha256_of(p)} for p in args.logs]
    manifests = _manifests_for(list(args.logs))
    run = {
        "command": command,
        "seed": int(args.seed),
        "preset": args.preset,
        "reward_set": args.reward,
        "reward_weights": [float(w) for w in model.reward.weights],
        "torque_scale_nm": model.torque_scale_nm,
        "control_period_s": float(args.control_period),
        "gear_decision_steps": int(args.gear_decision_steps),
        "dbc": str(dbc),
        "dbc_sha256": sha256_of(dbc),
        "git_commit": _git_commit(),
        "wall_time_s": time.perf_counter() - t0,
        "learner_updates": learner.num_updates,
        "critic_warmup_updates": args.critic_warmup_updates,
        "missing_mu": args.missing_mu,
        "mu_note": mu_note,
        "bc": {k: float(v) for k, v in bc.items()},
        "logs": logs,
        "manifests": manifests,
        "quality": rep.as_dict(),
        "final_metrics": {k: float(v) for k, v in metrics.items()},
    }
    save_checkpoint(out / "last.pt", learner, None, run)
    (out / "run.json").write_text(json.dumps(run, indent=2) + "\n")
    if args.export is not None:
        export_offline_policy(learner, args.export, run, model)
        print(f"exported {args.export} (metadata ecoshift.offline names the logs and manifests)")
    print(
        f"done: {learner.num_updates} updates in {run['wall_time_s']:.0f} s; "
        f"evaluate with: ecoshift evaluate --controller {args.export or 'P.onnx'} --cycle ftp_hudds"
    )
    return run


def export_offline_policy(learner, path: Path, run: dict, model) -> None:
    """Export with ``training.export.export_policy`` (parity-checked), then add the
    ``ecoshift.offline`` record (logs, manifests, seeds, command) and rewrite the manifest."""
    import onnx

    from training.export import (
        METADATA_PREFIX,
        PolicyMetadata,
        Provenance,
        _write_policy,
        export_policy,
    )

    cycles = sorted({c for m in run["manifests"] for c in m.get("cycles", [])}) or ["logs"]
    meta = PolicyMetadata(
        torque_scale_nm=float(run["torque_scale_nm"]),
        control_period_s=float(run["control_period_s"]),
        dbc_sha256=str(run["dbc_sha256"]),
        gear_ratios=tuple(float(r) for r in model.spec.drivetrain.gear_ratios),
        final_drive=float(model.spec.drivetrain.final_drive_ratio),
        reward_weights=tuple(run["reward_weights"]),
        reward_set=str(run["reward_set"]),
        gear_decision_steps=int(run.get("gear_decision_steps", 1)),
        provenance=Provenance(
            command=str(run["command"]),
            seed=int(run["seed"]),
            git_commit=str(run["git_commit"]),
            wall_time_s=float(run["wall_time_s"]),
            preset=str(run["preset"]),
            training_cycles=0,
            training_cycle_names=tuple(str(c) for c in cycles),
            learner_updates=int(run["learner_updates"]),
            export_command=str(run["command"]),
            export_git_commit=str(run["git_commit"]),
        ),
    )
    export_policy(learner.actor, path, meta)
    mdl = onnx.load(str(path))
    entry = mdl.metadata_props.add()
    entry.key = METADATA_PREFIX + "offline"
    q = run["quality"]
    entry.value = json.dumps(
        {
            "trained_from": "logs only (no simulator calls during training)",
            "command": run["command"],
            "seed": run["seed"],
            "logs": run["logs"],
            "manifests": run["manifests"],
            "collect_seeds": sorted({s for m in run["manifests"] for s in m.get("seeds", [])}),
            "missing_mu": run["missing_mu"],
            "mu_note": run["mu_note"],
            "transitions_kept": q["transitions_kept"],
            "transitions_dropped": q["transitions_dropped"],
            "behaviour_mu": q["behaviour_mu"],
        },
        sort_keys=True,
    )
    _write_policy(Path(path), mdl)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ecoshift train --from-logs``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    try:
        from training.train import check_out_dir

        check_out_dir(args.out, resume=False, overwrite=args.overwrite, can_resume=False)
        train_from_logs(args, argv)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"ecoshift train --from-logs: error: {exc}", file=sys.stderr)
        return 2
    return 0


# --------------------------------------------------------------------------- iterate


def build_iterate_parser() -> argparse.ArgumentParser:
    from controller.bus import add_bus_arguments

    p = argparse.ArgumentParser(
        prog="ecoshift collect-train",
        description="Rounds of collect -> train from the logs -> export -> collect with it.",
    )
    add_bus_arguments(p)
    p.add_argument("--rounds", type=int, default=2, help="rounds (default 2)")
    p.add_argument("--policy", default="baseline", help="round 0's logging policy")
    p.add_argument("--cycle", action="append", default=None, help="cycle(s) to collect on")
    p.add_argument("--seeds", type=int, nargs="+", default=[1], help="seeds of round 0")
    p.add_argument("--out", type=Path, required=True, help="OUT/round_<i>/{logs,train,policy.onnx}")
    p.add_argument("--updates", type=int, default=2000, help="MPO updates per round")
    p.add_argument("--critic-warmup-updates", type=int, default=500)
    p.add_argument("--bc-steps", type=int, default=2000)
    p.add_argument("--missing-mu", choices=("dirac", "bc"), default="dirac")
    p.add_argument("--reward", default="A", choices=("A", "B"))
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seed", type=int, default=0, help="learner seed")
    p.add_argument("--max-periods", type=int, help="stop each drive after N periods")
    p.add_argument("--no-progress", action="store_true")
    return p


def iterate_main(argv: list[str] | None = None) -> int:
    """``ecoshift collect-train``: round i collects with round i-1's policy (seeds shifted by
    i x len(seeds)), trains on all logs so far (continuing round i-1's learner), exports."""
    from training.collect import check_inputs, collect, open_collect_bus

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_iterate_parser().parse_args(argv)
    if args.rounds < 1:
        print("ecoshift collect-train: --rounds must be >= 1", file=sys.stderr)
        return 2
    cycles = args.cycle or ["ftp_hudds"]
    try:
        check_inputs(args.policy, cycles)  # before a bus or a hub
    except (FileNotFoundError, RuntimeError, ValueError) as exc:
        print(f"ecoshift collect-train: error: {exc}", file=sys.stderr)
        return 2
    interface, channel, hub = open_collect_bus(args.interface, args.channel)
    policy = args.policy
    logs: list[Path] = []
    ckpt = None
    try:
        for r in range(args.rounds):
            rd = args.out / f"round_{r}"
            seeds = [s + r * len(args.seeds) for s in args.seeds]
            print(f"round {r}: collect with {policy}, seeds {seeds}", flush=True)
            man = collect(
                policy,
                cycles,
                seeds,
                rd / "logs",
                interface,
                channel,
                max_periods=args.max_periods,
                progress=not args.no_progress,
                command=shlex.join(["ecoshift", "collect-train", *argv]) + f"  # round {r}",
            )
            logs += [rd / "logs" / run["log"] for run in man["runs"]]
            exp = rd / "policy.onnx"
            targv = [
                "--from-logs",
                *map(str, logs),
                "--out",
                str(rd / "train"),
                "--export",
                str(exp),
                "--updates",
                str(args.updates),
                "--critic-warmup-updates",
                str(args.critic_warmup_updates),
                "--bc-steps",
                str(args.bc_steps),
                "--missing-mu",
                args.missing_mu,
                "--reward",
                args.reward,
                "--preset",
                args.preset,
                "--seed",
                str(args.seed + r),
            ]
            if ckpt is not None:
                targv += ["--init", str(ckpt)]
            if args.no_progress:
                targv.append("--no-progress")
            rc = main(targv)
            if rc != 0:
                return rc
            ckpt = rd / "train" / "last.pt"
            policy = str(exp)
    except (FileNotFoundError, RuntimeError, ValueError) as exc:
        print(f"ecoshift collect-train: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if hub is not None:
            hub.stop()
    print(f"final policy: {policy}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
