"""Learner configuration: frozen dataclasses with the paper's Table 1 values as defaults.

What "batch size 3072" means here
---------------------------------
Table 1 gives a batch of 3072 next to 15 Retrace steps. The critic is trained on *sequences*, so
this implementation reads the batch as a count of **states**: one batch is
``sequences_per_batch`` windows, each of ``retrace_steps`` transitions, i.e. ``retrace_steps + 1``
observed states (the extra one is the bootstrap state s_K). The ``paper`` preset uses
192 windows x 16 states = 3072 states. Every one of those states is scored by the MPO E-step
(M torque samples x 3 gears through the target critic), 192 x 15 = 2880 transitions get a
Retrace target, and every valid non-terminal state enters the M-step. Reading 3072 as 3072
*windows* would be 46k states per update, 15x the paper preset's ~0.84 s per update on 2 cores
(``bench/learner_bench.py``), far from anything trainable on this machine.

Presets
-------
``paper``  Table 1 verbatim (plus documented choices for values the paper does not give).
``cpu``    Same algorithm and constraints, a smaller batch (32 windows x 16 states = 512 states
           per update) and M = 20 action samples, sized so that a whole training run (warm
           start, 4-6 ftp_hudds cycles = 7-11k updates, per-cycle evaluations) takes under an
           hour on 2 cores - with the reward-A and reward-B runs side by side, one core each.
           See :data:`CPU_PRESET_RATIONALE` for the timings it was sized from.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "CPU_PRESET_RATIONALE",
    "KL_BOUND_FLAGS",
    "PRESETS",
    "LearnerConfig",
    "ReplayConfig",
    "TrainPreset",
    "add_kl_bound_flags",
    "apply_kl_bound_flags",
    "get_preset",
]


def _require(condition: bool, cls: str, name: str, value: Any, rule: str) -> None:
    """Raise a ValueError naming the config class, the field, the bad value and the rule."""
    if not condition:
        raise ValueError(f"{cls}.{name}={value!r} is invalid: {rule}")


@dataclass(frozen=True)
class LearnerConfig:
    """Hyper-parameters of the hybrid MPO + Retrace learner (defaults = paper, Table 1)."""

    actor_lr: float = 1e-5
    """Adam learning rate of the actor (Table 1: 1e-5)."""

    critic_lr: float = 1e-4
    """Adam learning rate of the critic (Table 1: 1e-4)."""

    dual_lr: float = 1e-2
    """Adam learning rate of the dual variables (eta and the three alphas). Not in Table 1; 1e-2
    as in acme and tonic. Built from this field only, never from the actor's optimiser settings
    (mpo_notes pitfall 2: tonic silently reuses the actor lr for the duals)."""

    epsilon_eta: float = 0.1
    """E-step KL bound epsilon, Table 1's "dual constraint" (0.1): how far the non-parametric
    improved policy q may move from the target policy, in nats per state."""

    epsilon_mean: float = 0.1
    """M-step KL bound on the torque mean, epsilon_mu (Table 1: 0.1)."""

    epsilon_std: float = 1e-3
    """M-step KL bound on the torque standard deviation, epsilon_sigma (Table 1: 0.001)."""

    epsilon_gear: float = 0.1
    """M-step KL bound on the categorical gear command, epsilon_d (Table 1: 0.1)."""

    alpha_init: float = 10.0
    """Initial value of each Lagrange multiplier alpha_mean, alpha_std, alpha_gear (Table 1:
    alpha_d = alpha_c = 10). Stored as softplus(theta) + 1e-8, so theta starts at
    softplus^-1(alpha_init)."""

    alpha_min: float = 1e-3
    """Floor of each alpha after every dual step (the projection onto alpha >= 0). Not in
    Table 1. acme clamps theta at -18 (alpha ~ 1.5e-8), from where Adam at 1e-2 needs ~1800
    steps to climb back (mpo_notes pitfall 5); a floor of 1e-3 (theta ~ -6.9) halves that."""

    eta_init: float = 1.0
    """Initial E-step temperature eta. Not in Table 1. Eq. (7) rewards are normalised to about
    [-1, 0] per step, so the spread of Q over torque samples of one state is O(0.1-1) and
    eta ~ 1 starts the weights neither uniform nor one-hot (mpo_notes pitfall 5)."""

    eta_min: float = 1e-3
    """Floor of eta after every dual step; keeps Q/eta finite in float32."""

    retrace_steps: int = 15
    """Window length K in transitions for Retrace (Table 1: 15). A window holds K+1 states."""

    num_action_samples: int = 40
    """Torque samples M per state in the E-step (Table 1: 40). Each is scored with all three
    gear commands, so the target critic is evaluated 3*M times per state."""

    sequences_per_batch: int = 192
    """Windows per learner update. 192 windows x (15 + 1) states = 3072 states = Table 1's
    batch size (see the module docstring)."""

    discount: float = 0.99
    """Discount gamma (Table 1: 0.99)."""

    retrace_lambda: float = 0.9
    """Retrace trace-decay lambda (Table 1: 0.9)."""

    target_update: str = "hard"
    """How the target actor and critic follow the online ones: "hard" copies both every
    ``target_update_period`` updates (acme's default), "polyak" averages with
    ``target_tau`` after every update (tonic). Not in Table 1."""

    target_update_period: int = 100
    """Updates between hard target copies (acme: 100). Used when target_update == "hard"."""

    target_tau: float = 0.005
    """Polyak rate: target <- (1 - tau) target + tau online. Used when target_update == "polyak"."""

    grad_clip_norm: float = 40.0
    """Global gradient-norm clip applied separately to actor and critic (acme: 40). 0 disables."""

    hidden_sizes: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of the actor trunk and of the critic (paper: 3 x 256)."""

    std_min: float = 1e-2
    """Floor of the torque std in normalised units: std = std_min + (1 - std_min) sigmoid(x).
    Keeps Gaussian log-densities, and so the Retrace ratios pi/mu, bounded."""

    hold_logit_init: float = 0.0
    """Initial bias of the "hold" gear logit (0 = uniform over allowed gear commands at start).
    A positive value makes the untrained policy shift less often. Not in the paper."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        for name in ("actor_lr", "critic_lr", "dual_lr"):
            v = getattr(self, name)
            _require(math.isfinite(v) and v > 0, c, name, v, "must be a finite number > 0")
        for name in ("epsilon_eta", "epsilon_mean", "epsilon_std", "epsilon_gear"):
            v = getattr(self, name)
            _require(math.isfinite(v) and v > 0, c, name, v, "KL bound must be finite and > 0")
        _require(
            math.isfinite(self.alpha_min) and self.alpha_min > 0,
            c,
            "alpha_min",
            self.alpha_min,
            "must be finite and > 0",
        )
        _require(
            math.isfinite(self.alpha_init) and self.alpha_init >= self.alpha_min,
            c,
            "alpha_init",
            self.alpha_init,
            f"must be finite and >= alpha_min ({self.alpha_min})",
        )
        _require(
            math.isfinite(self.eta_min) and self.eta_min > 0,
            c,
            "eta_min",
            self.eta_min,
            "must be finite and > 0",
        )
        _require(
            math.isfinite(self.eta_init) and self.eta_init >= self.eta_min,
            c,
            "eta_init",
            self.eta_init,
            f"must be finite and >= eta_min ({self.eta_min})",
        )
        for name in ("retrace_steps", "num_action_samples", "sequences_per_batch"):
            v = getattr(self, name)
            _require(
                isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                c,
                name,
                v,
                "must be an int >= 1",
            )
        _require(0.0 <= self.discount < 1.0, c, "discount", self.discount, "must be in [0, 1)")
        _require(
            0.0 <= self.retrace_lambda <= 1.0,
            c,
            "retrace_lambda",
            self.retrace_lambda,
            "must be in [0, 1]",
        )
        _require(
            self.target_update in ("hard", "polyak"),
            c,
            "target_update",
            self.target_update,
            'must be "hard" or "polyak"',
        )
        _require(
            isinstance(self.target_update_period, int) and self.target_update_period >= 1,
            c,
            "target_update_period",
            self.target_update_period,
            "must be an int >= 1",
        )
        _require(
            0.0 < self.target_tau <= 1.0, c, "target_tau", self.target_tau, "must be in (0, 1]"
        )
        _require(
            math.isfinite(self.grad_clip_norm) and self.grad_clip_norm >= 0,
            c,
            "grad_clip_norm",
            self.grad_clip_norm,
            "must be finite and >= 0 (0 disables clipping)",
        )
        _require(
            len(self.hidden_sizes) >= 1
            and all(isinstance(h, int) and h >= 1 for h in self.hidden_sizes),
            c,
            "hidden_sizes",
            self.hidden_sizes,
            "must be a non-empty tuple of ints >= 1",
        )
        _require(0.0 < self.std_min < 1.0, c, "std_min", self.std_min, "must be in (0, 1)")
        _require(
            math.isfinite(self.hold_logit_init),
            c,
            "hold_logit_init",
            self.hold_logit_init,
            "must be finite",
        )

    @property
    def states_per_batch(self) -> int:
        """States in one update: sequences_per_batch x (retrace_steps + 1)."""
        return self.sequences_per_batch * (self.retrace_steps + 1)

    @property
    def transitions_per_batch(self) -> int:
        """Transitions with a Retrace target in one update: sequences x retrace_steps."""
        return self.sequences_per_batch * self.retrace_steps

    def batch_layout(self) -> str:
        """One line describing the batch, for logs and benches."""
        return (
            f"{self.sequences_per_batch} windows x {self.retrace_steps + 1} states "
            f"= {self.states_per_batch} states ({self.transitions_per_batch} transitions), "
            f"M={self.num_action_samples} torque samples x 3 gears per state"
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-type dict (lists for tuples), safe for JSON and torch.load(weights_only=True)."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LearnerConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"LearnerConfig: unknown field(s) {unknown}")
        d = dict(data)
        if "hidden_sizes" in d:
            d["hidden_sizes"] = tuple(int(h) for h in d["hidden_sizes"])
        return cls(**d)


@dataclass(frozen=True)
class ReplayConfig:
    """Replay buffer sizing (not in Table 1)."""

    capacity_transitions: int = 1_000_000
    """Total transitions kept across all streams (oldest overwritten first, per stream)."""

    min_transitions_to_learn: int = 10_000
    """Transitions to collect before the first learner update."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _require(
            isinstance(self.capacity_transitions, int) and self.capacity_transitions >= 1,
            c,
            "capacity_transitions",
            self.capacity_transitions,
            "must be an int >= 1",
        )
        _require(
            isinstance(self.min_transitions_to_learn, int)
            and 0 <= self.min_transitions_to_learn <= self.capacity_transitions,
            c,
            "min_transitions_to_learn",
            self.min_transitions_to_learn,
            f"must be an int in [0, capacity_transitions={self.capacity_transitions}]",
        )


@dataclass(frozen=True)
class TrainPreset:
    """A named bundle of learner and replay settings plus the learner-update budget."""

    name: str
    """Preset name, recorded in checkpoints and policy metadata."""

    learner: LearnerConfig = field(default_factory=LearnerConfig)
    """Learner hyper-parameters."""

    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """Replay sizing."""

    max_learner_updates: int = 100_000
    """Learner updates in a full run. With the cpu preset this bounds the learner's wall time
    (updates / measured updates-per-second, see CPU_PRESET_RATIONALE)."""

    def __post_init__(self) -> None:
        _require(bool(self.name), "TrainPreset", "name", self.name, "must be non-empty")
        _require(
            isinstance(self.max_learner_updates, int) and self.max_learner_updates >= 1,
            "TrainPreset",
            "max_learner_updates",
            self.max_learner_updates,
            "must be an int >= 1",
        )


CPU_PRESET_RATIONALE = """\
Measured with `python bench/learner_bench.py --updates 10 --threads T` (torch 2.13 CPU, this
2-core machine otherwise idle, synthetic windows):
  paper: 192 windows x 16 states = 3072 states, M=40 -> 0.84 s per update with 2 threads
         (1.2 updates/s), 1.6 s with 1 thread; 10^5 updates ~ 23 h of learner time alone.
  cpu:   32 windows x 16 states = 512 states, M=20   -> 83-95 ms per update with 2 threads
         (~11 updates/s), 141-150 ms with 1 thread (~7 updates/s).
Inside `ecoshift train` the learner alternates with the simulator and torch's acting calls in one
process. There 2 torch threads are a trap: interleaving them with the numba/numpy simulator
measured 755 ms per update and 5.5 ms per act call (against 155 ms and 0.35 ms with 1 thread),
the OpenMP pool fighting the simulator for the second core. `ecoshift train` therefore defaults
to 1 torch thread, and the two shipped runs (reward A and B) train side by side, one core each.
Budget of one cpu-preset run (see docs/training.md): a training cycle is one pass of 8 trucks
over ftp_hudds = 29,350 env steps with one update every 16 -> 1,834 updates; measured 6.5-8 min
per cycle with both runs sharing the machine. The shipped runs did 4 cycles (7,337 updates) plus
the warm start (~2 min) in 28 min each, side by side; 6 cycles take ~45 min: under the hour on
2 cores, for both policies at once.
The window stays 15 steps (Table 1's Retrace horizon, which sets the critic's bias/variance);
the batch and M (acme's default of 20) shrink instead. The actor lr is raised to 1e-4 (acme's
and tonic's order) because with ~10^4 updates the Table 1 rate of 1e-5 barely moves the policy,
while the KL bounds still cap each step. Everything else (constraints, gamma, lambda, alpha
init, network sizes) is Table 1. ``max_learner_updates`` (15,000) is an upper bound for
benches; the training loop's budget is ``--cycles`` x updates per cycle."""

PRESETS: dict[str, TrainPreset] = {
    "paper": TrainPreset(name="paper"),
    "cpu": TrainPreset(
        name="cpu",
        learner=LearnerConfig(
            actor_lr=1e-4,
            sequences_per_batch=32,
            num_action_samples=20,
            # KL bounds per update (docs/training.md "Why the runs collapsed"): Table 1's 0.1
            # moved the policy ~18 nats per cycle, far beyond what the critic supports; the
            # torque mean is held 10x tighter than the gear head, because under weights A
            # every reward MPO gains by reshaping torque is bought with fuel.
            epsilon_eta=0.01,
            epsilon_mean=0.001,
            epsilon_gear=0.01,
        ),
        replay=ReplayConfig(capacity_transitions=300_000, min_transitions_to_learn=2_000),
        max_learner_updates=15_000,
    ),
    "smoke": TrainPreset(
        name="smoke",
        learner=LearnerConfig(
            actor_lr=1e-4,
            hidden_sizes=(32, 32),
            sequences_per_batch=8,
            num_action_samples=8,
        ),
        replay=ReplayConfig(capacity_transitions=50_000, min_transitions_to_learn=1_000),
        max_learner_updates=2_000,
    ),
}
"""Named presets. ``paper`` = Table 1; ``cpu`` = 2-core budget (see CPU_PRESET_RATIONALE);
``smoke`` = a tiny network and batch, so ``ecoshift train --smoke`` runs the whole chain (warm
start, training, evaluation, export) in about a minute (training/train.py's RUN_DEFAULTS)."""


def get_preset(name: str) -> TrainPreset:
    """Return the preset called ``name``; an unknown name is an error listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}") from None


#: ``LearnerConfig`` fields the trainers' command lines may override (flag = field name with
#: dashes): the KL bounds of the E-step and of the M-step's heads.
KL_BOUND_FLAGS: dict[str, str] = {
    "epsilon_eta": "E-step KL bound (Table 1's dual constraint)",
    "epsilon_mean": "M-step KL bound on the torque mean (epsilon_mu)",
    "epsilon_gear": "M-step KL bound on the gear head (epsilon_d)",
}


def add_kl_bound_flags(parser: Any) -> None:
    """``--epsilon-eta``, ``--epsilon-mean``, ``--epsilon-gear`` on an argparse parser."""
    for name, what in KL_BOUND_FLAGS.items():
        parser.add_argument(
            "--" + name.replace("_", "-"), type=float, help=f"override the preset's {what}"
        )


def apply_kl_bound_flags(cfg: LearnerConfig, args: Any) -> LearnerConfig:
    """``cfg`` with the KL bounds given on the command line (validated by LearnerConfig)."""
    given = {k: getattr(args, k) for k in KL_BOUND_FLAGS if getattr(args, k, None) is not None}
    return dataclasses.replace(cfg, **given)
