"""Helpers for the offline-trainer tests: a small drivable ONNX policy and a short cycle."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from cycle_files import write_trapezoid_cycle

from controller.drivetrain import kinematic_engine_speed_rpm
from controller.vehicle_spec import VehicleSpec
from training.export import PolicyMetadata, Provenance, export_policy
from training.from_logs import RewardModel
from training.networks import Actor


def write_short_cycle(path: Path, cruise_mps: float = 12.0) -> Path:
    """40 s: 3 s idle, accelerate 15 s, cruise 10 s, brake 10 s, 2 s idle."""
    return write_trapezoid_cycle(path, 3, 15, 10, 10, 2, cruise_mps)


def drivable_policy(path: Path, steps: int = 300, std: float = 0.02, seed: int = 0) -> Path:
    """Export a small actor cloned from a simple rule (torque ~ m A_des r_w, shift by engine
    speed), so an exploring controller drives the cycle and the supervisor mostly passes it."""
    torch.manual_seed(seed)
    spec = VehicleSpec()
    dt = spec.drivetrain
    scale = RewardModel().torque_scale_nm
    rng = np.random.default_rng(seed)
    n = 4096
    v = rng.uniform(0, 25, n)
    gear = rng.integers(1, dt.num_gears + 1, n)
    a_des = rng.uniform(-2.5, 1.5, n)
    obs = np.stack([v, a_des + rng.normal(0, 0.1, n), a_des, gear], 1).astype(np.float32)
    mask = dt.feasible_shift_mask(v, gear).astype(np.float32)
    torque = (spec.mass_kg * (a_des + 0.15) * dt.wheel_radius_m) / scale
    rpm = kinematic_engine_speed_rpm(v, dt.total_ratio(gear), dt.wheel_radius_m)
    target = np.where(
        (rpm > 1500) & (mask[:, 2] > 0), 2, np.where((rpm < 900) & (mask[:, 0] > 0), 0, 1)
    )
    actor = Actor(obs.mean(0), obs.std(0) + 1e-3, hidden_sizes=(32, 32))
    opt = torch.optim.Adam(actor.parameters(), lr=3e-3)
    o, m = torch.as_tensor(obs), torch.as_tensor(mask)
    tq, tg = torch.as_tensor(torque, dtype=torch.float32), torch.as_tensor(target)
    for _ in range(steps):
        out = actor(o, m)
        loss = (
            (((out.mean - tq) / 0.01) ** 2).mean()
            + torch.nn.functional.cross_entropy(out.gear_logits, tg)
            + (((out.std - std) / std) ** 2).mean()
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    meta = PolicyMetadata(
        torque_scale_nm=scale,
        control_period_s=0.1,
        dbc_sha256="0" * 64,
        gear_ratios=tuple(dt.gear_ratios),
        final_drive=dt.final_drive_ratio,
        reward_weights=(0.65, 0.095, 0.15, 0.1, 0.005),
        reward_set="A",
        provenance=Provenance(
            command="tests/training/offline_helpers.py drivable_policy",
            seed=seed,
            git_commit="test",
            wall_time_s=0.0,
            preset="test",
            training_cycles=0,
        ),
    )
    export_policy(actor, path, meta, parity_states=200)
    return path
