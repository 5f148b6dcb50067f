"""Synthetic variations of drive cycles, for training on more than one trace.

Why. A policy trained on one trace learns that trace: the shipped cycles a user evaluates on
(and the heavy-duty cycles held back from training) differ in speed level, acceleration and
stop pattern. These variants are built *only* from the cycles given to them (the training
cycles), so every held-out cycle stays unseen:

* **micro-trip shuffle** — the trace is cut at its stops (runs of zero speed) into micro-trips,
  which are put back together in a seeded random order: other stop patterns, the same physics;
* **speed scaling** by ``s`` — every speed times ``s`` (a slower or faster road);
* **time scaling** by ``tau`` — every time times ``tau``; with speed scaling, accelerations scale
  by ``s / tau`` (``tau > 1`` gives the gentler accelerations of heavy-duty traffic).

Everything is a pure function of its inputs and the seed, so a training run's cycle is
reproducible from its command line (and ``--resume`` finds the same cycle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_sim.cycles import Cycle, CycleError, concatenate

__all__ = ["VariantSpec", "augmented_mix", "make_variant", "micro_trips", "variant_specs"]

STOP_SPEED_MPS = 0.05
"""Speeds at or below this count as standstill when cutting a trace into micro-trips."""


@dataclass(frozen=True)
class VariantSpec:
    """One synthetic variant: shuffle seed and the speed and time scales."""

    shuffle_seed: int
    speed_scale: float
    time_scale: float

    def label(self) -> str:
        return f"v{self.shuffle_seed}_s{self.speed_scale:.2f}_t{self.time_scale:.2f}"


def micro_trips(cycle: Cycle) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cut a trace at its stops: each piece is (time from 0, speed), starting and ending at rest
    where the original does. A trace without an inner stop is one piece."""
    v, t = cycle.speed_mps, cycle.time_s
    moving = v > STOP_SPEED_MPS
    pieces: list[tuple[np.ndarray, np.ndarray]] = []
    start = 0
    i = 1
    n = len(v)
    while i < n:
        # a cut point: the last standstill sample before motion resumes
        if not moving[i - 1] and moving[i] and i - 1 > start and moving[start:i].any():
            pieces.append((t[start:i] - t[start], v[start:i]))
            start = i - 1
        i += 1
    pieces.append((t[start:] - t[start], v[start:]))
    return pieces


def make_variant(cycle: Cycle, spec: VariantSpec) -> Cycle:
    """The variant ``spec`` of ``cycle`` (see the module docstring)."""
    if not (0.2 <= spec.speed_scale <= 2.0 and 0.2 <= spec.time_scale <= 5.0):
        raise CycleError(
            f"variant {spec.label()}: speed scale must be in [0.2, 2] and time scale in [0.2, 5]"
        )
    pieces = micro_trips(cycle)
    order = np.random.default_rng(spec.shuffle_seed).permutation(len(pieces))
    times, speeds, offset = [], [], 0.0
    for j, idx in enumerate(order):
        pt, pv = pieces[idx]
        if j > 0:
            offset += 1.0  # one second at rest between joined pieces
        times.append(pt * spec.time_scale + offset)
        speeds.append(pv * spec.speed_scale)
        offset = float(times[-1][-1])
    return Cycle(
        name=f"{cycle.name}~{spec.label()}",
        time_s=np.concatenate(times),
        speed_mps=np.concatenate(speeds),
        source=f"variant {spec.label()} of {cycle.source}",
    )


def variant_specs(count: int, seed: int) -> list[VariantSpec]:
    """``count`` seeded variant specs: speed x U(0.75, 1.10), time x U(0.90, 1.40)."""
    if count < 0:
        raise ValueError(f"variant count {count} must be >= 0")
    rng = np.random.default_rng(seed)
    return [
        VariantSpec(
            shuffle_seed=int(rng.integers(0, 2**31 - 1)),
            speed_scale=float(np.round(rng.uniform(0.75, 1.10), 2)),
            time_scale=float(np.round(rng.uniform(0.90, 1.40), 2)),
        )
        for _ in range(count)
    ]


def augmented_mix(cycle: Cycle, count: int, seed: int) -> Cycle:
    """``cycle`` followed by ``count`` seeded variants of it, back to back; ``count = 0`` is
    ``cycle`` itself. The name records the count and seed (``ftp_hudds+aug2@7``)."""
    if count == 0:
        return cycle
    parts = [cycle] + [make_variant(cycle, s) for s in variant_specs(count, seed)]
    return concatenate(f"{cycle.name}+aug{count}@{seed}", parts)
